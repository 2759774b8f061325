"""The study report: Markdown, one self-contained HTML file, metrics.json / metrics.csv.

Data flow: :class:`~toolbox.studies.study.Study` -> :func:`report_data` (JSON-able rows and
context) -> :func:`build_document` (a list of blocks) -> :func:`render_markdown` /
:func:`render_html`.  Both documents are rendered from the same blocks, so they
say the same things.  Figures are drawn by :mod:`toolbox.report.figures` (from the
results) in :func:`write_report`, which builds everything in a temporary
directory next to the output and swaps it in only at the end.

Traceability.  Every table is preceded by an HTML comment
``<!-- table {"source": "runs", "columns": [...]} -->`` naming, per column, the
JSON path of its values in the row of ``metrics.json`` whose ``id`` is in the
first column (``"metrics.iae_position"``, ``"learning.estimate.0"``, ...); the
tests parse the tables back and compare.  ``"source": "errata"`` tables come
from the derivation's ``errata.json`` (rows by position).

Headlines and findings.  The report opens with at most eight headlines chosen by the
rules of :mod:`toolbox.report.headlines` (the answer first: who has the lowest IAE, by how
much against ``nn``, at what torque), each linked to the table it comes from; the first
figure (the first scenario's position errors) follows them, on the first screen; the
full generated findings (:func:`findings`) follow.  Every number and every comparison in
them is computed, nothing is typed in.  Bounds (``Controller.kind == "bound"``) have
their own rows and are never ranked with the controllers.

Reruns.  ``report.md``, ``report.html``, ``metrics.json``, ``metrics.csv`` and the
figures are deterministic (:data:`DETERMINISTIC_FILES`): an unchanged checkout gives the
same bytes.  What changes per execution (commit, platform, date, wall times, figure
cache statistics) goes to ``provenance.json`` (:meth:`ReportData.provenance_json`),
which ``.gitignore`` keeps out of the tree.
"""
from __future__ import annotations

import base64
import csv
import hashlib
import html
import io
import json
import math
import os
import platform
import re
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from toolbox.core import jsonio
from toolbox.report.headlines import (
    HEADINGS,
    controller_kind,
    headline_items,
    implausible,
    implausible_text,
    ranking,
    slug,
    study_headlines,
)

__all__ = [
    "METRIC_COLUMNS",
    "ReportData",
    "build_document",
    "findings",
    "format_value",
    "render_html",
    "render_markdown",
    "report_data",
    "scenario_choices",
    "source_hash",
    "versions",
    "load_errata",
    "load_linearization",
    "load_compute_cost",
    "compute_cost_points",
    "relative_links",
    "report_outputs",
    "write_report",
]

ROOT = Path(__file__).resolve().parents[2]  # provenance only (source hash, git commit), never inputs

# metric key -> column header (all: lower is better)
METRIC_COLUMNS: tuple[tuple[str, str], ...] = (
    ("final_position_error", "final error [m]"),
    ("iae_position", "IAE [m s]"),
    ("max_position_error_after_event", "max error after event [m]"),
    ("rms_wheel_torque", "RMS torque [N m]"),
    ("torque_variation_rate", "torque variation [N m/s]"),
)
LOWER_IS_BETTER = {k for k, _ in METRIC_COLUMNS}
DASH = "–"


# =========================================================================== formatting


def format_value(x: Any, digits: int = 4) -> str:
    """Numbers with ``digits`` significant digits; None as a dash."""
    if x is None:
        return DASH
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, float)):
        if not math.isfinite(x):
            return str(x)
        if x == 0:
            return "0"
        return f"{x:.{digits}g}"
    return str(x)


def _pct(new: float, base: float) -> str:
    """``new`` relative to ``base`` as a signed percentage (or a factor when large)."""
    if base == 0:
        return "n/a"
    r = new / base
    if r >= 3 or r <= 1 / 3:
        return f"{r:.3g} times"
    ch = (r - 1) * 100
    if abs(ch) < 0.05:
        return "unchanged (< 0.05 %)"
    return f"{ch:+.1f} %"


def _rel_change(new: float, base: float) -> float:
    return (new - base) / base if base else math.inf


def _get(row: Mapping, path: str) -> Any:
    """``"metrics.iae_position"``, ``"learning.estimate.0"`` -> the value in a row (None if absent)."""
    node: Any = row
    for part in path.split("."):
        if node is None:
            return None
        if isinstance(node, Mapping):
            node = node.get(part)
        elif isinstance(node, (list, tuple)):
            try:
                node = node[int(part)]
            except (ValueError, IndexError):
                return None
        else:
            return None
    return node


def _code(s: str) -> str:
    return f"`{s}`"


# =========================================================================== document blocks


@dataclass
class Heading:
    level: int
    text: str

    @property
    def anchor(self) -> str:
        return _slug(self.text)


@dataclass
class Para:
    text: str


@dataclass
class Bullets:
    items: list[str]


@dataclass
class Table:
    header: list[str]
    rows: list[list[str]]
    source: str = "runs"
    columns: list[str] | None = None  # JSON path of each column (first: "id")
    caption: str = ""


@dataclass
class Image:
    path: str  # relative to the report directory (PNG)
    caption: str


@dataclass
class Code:
    text: str
    lang: str = ""


@dataclass
class Details:
    summary: str
    blocks: list


Block = Heading | Para | Bullets | Table | Image | Code | Details


_slug = slug  # one anchor rule for the headings, the contents and the headline links


# --------------------------------------------------------------------------- Markdown


def _md_cell(s: str) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def render_markdown(blocks: Sequence[Block]) -> str:
    out: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            out.append(f"{'#' * b.level} {b.text}\n")
        elif isinstance(b, Para):
            out.append(b.text + "\n")
        elif isinstance(b, Bullets):
            out.append("\n".join(f"- {it}" for it in b.items) + "\n")
        elif isinstance(b, Table):
            meta = {"source": b.source, "columns": b.columns}
            if b.caption:
                out.append(b.caption + "\n")
            lines = [f"<!-- table {jsonio.dumps(meta, indent=None)} -->",
                     "| " + " | ".join(_md_cell(h) for h in b.header) + " |",
                     "|" + "|".join("---" for _ in b.header) + "|"]
            lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in b.rows]
            out.append("\n".join(lines) + "\n")
        elif isinstance(b, Image):
            out.append(f"![{b.caption}]({b.path})\n\n*{b.caption}*\n")
        elif isinstance(b, Code):
            fence = "````" if "```" in b.text else "```"
            out.append(f"{fence}{b.lang}\n{b.text.rstrip()}\n{fence}\n")
        elif isinstance(b, Details):
            out.append(f"<details><summary>{html.escape(b.summary)}</summary>\n")
            out.append(render_markdown(b.blocks))
            out.append("</details>\n")
        else:  # pragma: no cover
            raise TypeError(f"unknown block {b!r}")
    return "\n".join(out)


# --------------------------------------------------------------------------- HTML

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;line-height:1.45;color:#222}
h1,h2,h3,h4{line-height:1.2}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:.6em 0 1.2em;font-size:.85em;display:block;overflow-x:auto}
th,td{border:1px solid #ccc;padding:.25em .5em;text-align:left;vertical-align:top}
th{background:#f3f3f3}tr:nth-child(even) td{background:#fafafa}
figure{margin:1em 0}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.85em;color:#555}
pre{background:#f6f8fa;padding:.8em;overflow-x:auto;font-size:.82em}
code{background:#f3f3f3;padding:0 .2em;border-radius:3px}pre code{background:none;padding:0}
.fail{color:#b00}details{margin:.5em 0}summary{cursor:pointer;font-weight:600}
"""

_INLINE_CODE = re.compile(r"`([^`]+)`")
_BOLD = re.compile(r"\*\*(.+?)\*\*")
_LINK = re.compile(r"\[([^\]]+)\]\(([^)\s]+)\)")


def _inline_html(text: str) -> str:
    """The Markdown subset used in blocks (code spans, bold, links) as HTML.

    Links to anything but an anchor in the page become plain text with the target
    shown as code: the HTML file refers to nothing outside itself."""
    codes: list[str] = []

    def keep(m):
        codes.append(m.group(1))
        return f"\x00{len(codes) - 1}\x00"

    s = _INLINE_CODE.sub(keep, text)
    s = html.escape(s, quote=False)
    s = _BOLD.sub(r"<strong>\1</strong>", s)

    def link(m):
        label, target = m.group(1), m.group(2)
        if target.startswith("#"):
            return f'<a href="{html.escape(target)}">{label}</a>'
        return f"{label} (<code>{html.escape(target)}</code>)"

    s = _LINK.sub(link, s)
    s = re.sub(r"\x00(\d+)\x00", lambda m: f"<code>{html.escape(codes[int(m.group(1))])}</code>", s)
    return s


def render_html(blocks: Sequence[Block], *, title: str, image_loader: Callable[[str], bytes]) -> str:
    """One self-contained page: CSS inline, every figure a ``data:`` URI (read through
    ``image_loader(relative path)``), no external references."""
    body: list[str] = []

    def emit(bs):
        for b in bs:
            if isinstance(b, Heading):
                body.append(f'<h{b.level} id="{b.anchor}">{_inline_html(b.text)}</h{b.level}>')
            elif isinstance(b, Para):
                body.append(f"<p>{_inline_html(b.text)}</p>")
            elif isinstance(b, Bullets):
                body.append("<ul>" + "".join(f"<li>{_inline_html(it)}</li>" for it in b.items) + "</ul>")
            elif isinstance(b, Table):
                if b.caption:
                    body.append(f"<p>{_inline_html(b.caption)}</p>")
                head = "".join(f"<th>{_inline_html(h)}</th>" for h in b.header)
                rows = "".join("<tr>" + "".join(f"<td>{_inline_html(c)}</td>" for c in r) + "</tr>" for r in b.rows)
                body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
            elif isinstance(b, Image):
                data = base64.b64encode(image_loader(b.path)).decode("ascii")
                alt = html.escape(b.caption)
                mime = "image/gif" if b.path.endswith(".gif") else "image/png"
                body.append(f'<figure><img alt="{alt}" src="data:{mime};base64,{data}">'
                            f"<figcaption>{_inline_html(b.caption)}</figcaption></figure>")
            elif isinstance(b, Code):
                body.append(f"<pre><code>{html.escape(b.text.rstrip())}</code></pre>")
            elif isinstance(b, Details):
                body.append(f"<details><summary>{_inline_html(b.summary)}</summary>")
                emit(b.blocks)
                body.append("</details>")
            else:  # pragma: no cover
                raise TypeError(f"unknown block {b!r}")

    emit(blocks)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><title>{html.escape(title)}"
            f"</title><style>{_CSS}</style></head>\n<body>\n" + "\n".join(body) + "\n</body></html>\n")


# =========================================================================== context


def versions() -> dict[str, str]:
    """Versions of Python and the packages the results depend on (read from the
    installed metadata; nothing is imported)."""
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("numpy", "casadi", "sympy", "scipy", "matplotlib", "pillow", "control"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            continue
    return out


def source_hash(root: Path = ROOT) -> str:
    """SHA-256 over the sources that determine the results: ``toolbox/`` and
    ``derivation/`` Python files and the scenario TOML files (paths and contents)."""
    h = hashlib.sha256()
    files = sorted([*root.glob("toolbox/**/*.py"), *root.glob("toolbox/scenarios/*.toml"),
                    *root.glob("derivation/**/*.py")])
    for p in files:
        if "__pycache__" in p.parts:
            continue
        h.update(p.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(p.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


_CHOICE = re.compile(r"\bchoice:\s*", re.I)


def scenario_choices(toml_text: str) -> list[str]:
    """Every ``# choice:`` comment of a scenario file as ``[table] key = value: text``
    (a comment-only line continues the previous choice)."""
    out: list[str] = []
    table = ""
    last_was_choice = False
    for line in toml_text.splitlines():
        stripped = line.strip()
        m_tab = re.match(r"^\[([^\]]+)\]", stripped)
        if m_tab:
            table = m_tab.group(1)
        code, sep, comment = line.partition("#")
        code, comment = code.strip(), comment.strip()
        if not sep:
            last_was_choice = False
            continue
        m = _CHOICE.search(comment)
        if m:
            text = comment[m.end():] if comment[: m.start()].strip() == "" else comment
            where = f"[{table}] " if table else ""
            if m_tab:
                code = ""
            out.append(f"{where}`{code}`: {text}" if code else text)
            last_was_choice = True
        elif not code and last_was_choice and out:
            out[-1] += " " + comment
        else:
            last_was_choice = False
    return out


def _git_describe(root: Path = ROOT) -> str | None:
    head = root / ".git" / "HEAD"
    try:
        ref = head.read_text().strip()
        if ref.startswith("ref: "):
            return (root / ".git" / ref[5:]).read_text().strip()
        return ref
    except OSError:
        return None


@dataclass
class ReportData:
    """Everything the documents are made of (JSON-able except nothing: all plain data)."""

    rows: list[dict]
    scenarios: dict[str, dict]  # name -> {description, toml, notes, events, choices, params, n_steps, dt, T}
    controllers: dict[str, str] = field(default_factory=dict)  # name -> description
    errata: list[dict] | None = None
    errata_source: str | None = None
    versions: dict[str, str] = field(default_factory=dict)
    source_hash: str = ""
    git_commit: str | None = None
    command: str = ""
    quick: bool = False
    timings: dict[str, float] = field(default_factory=dict)
    links: dict[str, str] = field(default_factory=dict)  # name -> relative path (exists)
    figures: dict[str, str] = field(default_factory=dict)  # key -> relative PNG path
    animations: dict[str, str] = field(default_factory=dict)  # scenario -> relative GIF path
    notes: list[str] = field(default_factory=list)  # e.g. "Pillow missing: ..."
    figure_stats: dict = field(default_factory=dict)  # {"drawn": n, "cached": n}
    linearization: list[dict] | None = None  # summary rows of `linearize`'s linearization.json
    linearization_source: str | None = None
    compute_cost: dict | None = None  # bench's compute-cost.json (study --cost), as read
    model: str | None = None  # a user's robot (its name) that every run simulates; None: the paper's models

    def metrics_json(self) -> dict:
        """The deterministic record of the study (committed): the same checkout and lock give
        the same bytes.  Wall times, the commit, the platform and cache statistics are in
        :meth:`provenance_json`."""
        return {"runs": [deterministic_row(r) for r in self.rows],
                "versions": {k: v for k, v in self.versions.items() if k not in VOLATILE_VERSIONS},
                "source_hash": self.source_hash, "command": self.command, "quick": self.quick,
                "scenarios": {k: {kk: vv for kk, vv in v.items() if kk != "toml"} for k, v in self.scenarios.items()}}

    def provenance_json(self) -> dict:
        """What changes from run to run with the same inputs (``provenance.json``, not tracked):
        the commit, the platform, the date, wall-clock times per stage and per run, figure cache
        statistics."""
        return {"format": "nhbot-provenance/1", "command": self.command, "created": _now(),
                "git_commit": self.git_commit,
                "environment": {k: v for k, v in self.versions.items() if k in VOLATILE_VERSIONS},
                "timings_s": {k: round(v, 3) for k, v in self.timings.items()},
                "figures": dict(self.figure_stats),
                "wall_time_s": {r["id"]: r.get("wall_time") for r in self.rows}}


#: keys of :func:`versions` that describe the machine, not the inputs (provenance only)
VOLATILE_VERSIONS = ("platform",)
#: keys of a run's row that are measurements of this execution (provenance only)
VOLATILE_ROW_KEYS = ("wall_time",)


def deterministic_row(row: Mapping) -> dict:
    """``row`` without its volatile keys (:data:`VOLATILE_ROW_KEYS`)."""
    return {k: v for k, v in row.items() if k not in VOLATILE_ROW_KEYS}


def _now() -> str:
    import datetime  # noqa: PLC0415

    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def load_errata(path: str | os.PathLike) -> list[dict]:
    """The rows of the derivation's ``errata.json`` (``python -m derivation``).

    Raises :class:`~toolbox.errors.UsageError` naming the file when it cannot be read or
    is not an errata list (a list of objects, or an object holding one)."""
    from toolbox.errors import UsageError  # noqa: PLC0415

    path = Path(path)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise UsageError(f"errata file {path}: cannot be read ({exc})") from None
    from toolbox.report.inputs import errata_problems, errata_rows  # noqa: PLC0415

    problems = errata_problems(raw)
    if problems:
        raise UsageError([f"errata file {path}: {p}" for p in problems])
    return errata_rows(raw)


def load_linearization(path: str | os.PathLike) -> list[dict]:
    """:func:`linearization_summary` of ``python -m toolbox linearize``'s ``linearization.json``
    (:class:`~toolbox.errors.UsageError` naming the file when it cannot be used)."""
    from toolbox.errors import UsageError  # noqa: PLC0415

    from toolbox.report.inputs import linearization_problems  # noqa: PLC0415

    path = Path(path)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise UsageError(f"linearization file {path}: cannot be read ({exc})") from None
    problems = linearization_problems(raw)
    if problems:
        raise UsageError([f"linearization file {path}: {p}" for p in problems])
    return linearization_summary(raw)


def load_compute_cost(path: str | os.PathLike) -> dict:
    """The bench's ``compute-cost.json`` (``python -m toolbox bench``; the study's ``--cost``), checked
    (:func:`toolbox.studies.compute_cost.document_problems`); :class:`~toolbox.errors.UsageError`
    naming the file when it cannot be read or used."""
    from toolbox.errors import UsageError  # noqa: PLC0415
    from toolbox.studies.compute_cost import document_problems  # noqa: PLC0415

    path = Path(path)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise UsageError(f"compute-cost file {path}: cannot be read ({exc})") from None
    problems = document_problems(raw)
    if problems:
        raise UsageError([f"compute-cost file {path}: {p}" for p in problems])
    return raw


def study_model(study) -> str | None:
    """The user model (resolved name) every run of ``study`` simulates, or None (a built-in model)."""
    from toolbox.model.loader import is_builtin  # noqa: PLC0415

    names = {dict(r.spec.options).get("plant_model") for r in study.records}
    names |= {dict(r.spec.options).get("controller_model") for r in study.records}
    names.discard(None)
    users = [n for n in names if not is_builtin(n)]
    return users[0] if len(users) == 1 and len(names) == 1 else None


def _model_label(model: str | None) -> str | None:
    if model is None:
        return None
    from toolbox.model.loader import _registered  # noqa: PLC0415

    m = _registered(model)
    return m.name if m is not None else str(model)


def report_data(study, *, command: str = "", errata: Sequence[Mapping] | str | os.PathLike | None = None,
                links: Mapping[str, str] | None = None,
                linearization: Sequence[Mapping] | str | os.PathLike | None = None,
                compute_cost: Mapping | str | os.PathLike | None = None) -> ReportData:
    """Rows and context of a :class:`~toolbox.studies.study.Study` (no figures yet).

    The report's inputs from the other commands are explicit arguments (nothing is read
    from the source tree): ``errata`` -- the rows of the derivation's ``errata.json`` or its
    path (None: the report says none was given); ``linearization`` -- the summary rows
    (:func:`load_linearization`) or the path of ``linearize``'s ``linearization.json``
    (None: no table); ``links`` -- {name: relative path} of the other reports the text
    links to (``errata``, ``lyapunov``, ``linearize``, ``gains``); ``compute_cost`` -- the bench's
    ``compute-cost.json`` document or its path (None: the section says how to get it)."""
    from toolbox.model.scenario import scenario_toml_text  # noqa: PLC0415
    from toolbox.studies.study import controller_descriptions  # noqa: PLC0415

    model = study_model(study)
    scen = {}
    for name in study.scenario_names:
        sc = study.scenarios[name]
        try:
            text = scenario_toml_text(sc.source or name)
        except Exception:  # noqa: BLE001 - a scenario built in memory has no file
            text = ""
        choices = scenario_choices(text)
        if model is None:
            params = {"m": sc.params.m, "I": sc.params.I, "d": sc.params.d, "R": sc.params.R, "r": sc.params.r}
        else:  # a user's robot: its own values (one rule: toolbox.model.params), its own choices
            from toolbox.model.params import is_builtin_scenario, model_values  # noqa: PLC0415

            params = model_values(model, sc)
            builtin = is_builtin_scenario(sc)
            given = () if builtin else tuple(sc.param_values)
            choices = [c for c in choices if not c.startswith("[params] ") or
                       c[len("[params] "):].lstrip("`").split(" ", 1)[0] in given]
            if builtin and text:  # the paper's [params] do not apply: the file as this robot runs it
                from toolbox.model.scenario_keys import with_model_params  # noqa: PLC0415

                text = with_model_params(text, model, params)
        scen[name] = {
            "description": sc.description, "toml": text, "source": sc.source and Path(sc.source).name,
            "notes": list(sc.notes), "events": [[t, lab] for t, lab in sc.events], "choices": choices,
            "params": params,
            "payload": None if sc.payload is None else {"time": sc.payload.time, "m": sc.payload.m, "I": sc.payload.I},
            "dt": sc.dt, "T": sc.T, "n_steps": sc.n_steps,
        }
    errata_src = lin_src = None
    if isinstance(errata, (str, os.PathLike)):
        errata_src, errata = str(errata), load_errata(errata)
    if isinstance(linearization, (str, os.PathLike)):
        lin_src, linearization = str(linearization), load_linearization(linearization)
    if isinstance(compute_cost, (str, os.PathLike)):
        compute_cost = load_compute_cost(compute_cost)
    return ReportData(
        rows=study.rows(), scenarios=scen, controllers=controller_descriptions(), model=_model_label(model),
        errata=list(errata) if errata is not None else None,
        errata_source=errata_src, versions=versions(), source_hash=source_hash(), git_commit=_git_describe(),
        command=command, quick=study.quick, timings=dict(study.timings), links=dict(links or {}),
        linearization=list(linearization) if linearization else None,
        linearization_source=lin_src if linearization else None,
        compute_cost=dict(compute_cost) if compute_cost is not None else None,
    )


def linearization_summary(raw: Mapping) -> list[dict]:
    """One row per scenario and loop of linearization.json: the slowest pole's real part,
    the smallest damping and the natural-frequency range over the sample times, and
    whether every sample is stable."""
    rows = []
    for sc in raw["scenarios"]:
        for name, loop in sc["loops"].items():
            samples = loop["samples"]
            if not samples:
                continue
            rows.append({
                "id": f"{sc['scenario']}/{name}", "scenario": sc["scenario"], "loop": name,
                "samples": len(samples),
                "max_real": max(float(x["max_real"]) for x in samples),
                "min_zeta": min(float(x["min_zeta"]) for x in samples),
                "wn_min": min(float(x["wn_range"][0]) for x in samples),
                "wn_max": max(float(x["wn_range"][1]) for x in samples),
                "stable": all(bool(x["stable"]) for x in samples),
            })
    return rows


# =========================================================================== findings


def _tables_of(row) -> list[str]:
    return [t[0] for t in row.get("tables", [])]


def _main_rows(rows, scenario):
    return [r for r in rows if r["scenario"] == scenario and "main" in _tables_of(r)]


def _find(rows, scenario, controller, variant="baseline"):
    for r in rows:
        if r["scenario"] == scenario and r["controller"] == controller and r["variant"] == variant:
            return r
    return None


def _metric(row, key):
    if row is None or row.get("status") != "ok":
        return None
    v = (row.get("metrics") or {}).get(key)
    return v if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def _status_text(row) -> str:
    if row["status"] == "diverged":
        at = (row.get("metrics") or {}).get("diverged_at")
        return f"diverged at t = {format_value(at)} s" if at is not None else "diverged"
    if row["status"] == "failed":
        return "failed" + (f" ({row['message']})" if row.get("message") else "")
    why = implausible(row)
    if why:
        return f"implausible ({implausible_text(why)})"
    return "ok"


def _scenario_order(rows) -> list[str]:
    return list(dict.fromkeys(r["scenario"] for r in rows))


def findings(rows: Sequence[Mapping], scenarios: Mapping[str, Mapping] | None = None) -> list[str]:
    """Sentences generated from the numbers of ``rows`` (metrics.json's runs)."""
    out: list[str] = []
    scenarios = scenarios or {}
    for sc in _scenario_order(rows):
        main = _main_rows(rows, sc)
        ok, bounds = ranking(rows, sc)  # implementable controllers ranked; bounds apart
        if ok:
            best = ok[0]
            s = (f"On `{sc}`, `{best['controller']}` has the lowest IAE of the position error among the "
                 f"implementable controllers ({format_value(_metric(best, 'iae_position'))} m s)")
            if len(ok) > 1:
                nxt = ok[1]
                gap = 1 - _metric(best, "iae_position") / _metric(nxt, "iae_position")
                s += (f", {gap * 100:.1f} % below the next best, `{nxt['controller']}` "
                      f"({format_value(_metric(nxt, 'iae_position'))} m s)")
            nn = next((r for r in ok if r["controller"] == "nn"), None)
            if nn is not None and nn is not best:
                rank = ok.index(nn) + 1
                s += (f"; `nn` (the paper's controller, derived laws) ranks {rank} of {len(ok)} "
                      f"({format_value(_metric(nn, 'iae_position'))} m s, "
                      f"{_metric(nn, 'iae_position') / _metric(best, 'iae_position'):.3g} times the best)")
            out.append(s + ".")
        if bounds:
            out.append(f"On `{sc}`, the bounds (not ranked): " + ", ".join(
                f"`{r['controller']}` {format_value(_metric(r, 'iae_position'))} m s" for r in bounds) + ".")
        odd = [r for r in main if implausible(r)]
        if odd:
            out.append(f"On `{sc}`, implausible runs (completed, but beyond what a wheel motor delivers; not "
                       "ranked): " + "; ".join(f"`{r['controller']}` {_status_text(r)}" for r in odd) + ".")
        bad = [r for r in main if r["status"] != "ok"]
        if bad:
            out.append(f"On `{sc}`, {len(bad)} of {len(main)} controllers did not complete: "
                       + "; ".join(f"`{r['controller']}` {_status_text(r)}" for r in bad) + ".")
        # derived vs printed learning law
        nn, pr = _find(rows, sc, "nn"), _find(rows, sc, "nn-printed")
        if nn is not None and pr is not None:
            a, b = _metric(nn, "iae_position"), _metric(pr, "iae_position")
            if a is not None and b is not None:
                word = "lower" if a < b else ("higher" if a > b else "equal")
                out.append(f"On `{sc}`, the derived learning law (`nn`) gives an IAE {word} than the printed "
                           f"law (38) (`nn-printed`): {format_value(a)} against {format_value(b)} m s "
                           f"(printed relative to derived: {_pct(b, a)}).")
            elif a is not None and pr["status"] != "ok":
                out.append(f"On `{sc}`, the printed learning law (38) (`nn-printed`) {_status_text(pr)}, "
                           f"while `nn` completes with IAE {format_value(a)} m s.")
        # learning: did W converge to the true base parameters?
        if nn is not None and nn.get("learning"):
            out.append(_learning_sentence(sc, nn["learning"]))
        # events
        evs = (scenarios.get(sc) or {}).get("events") or []
        if evs and main:
            after = sorted([(r["controller"], _metric(r, "max_position_error_after_event")) for r in main
                            if _metric(r, "max_position_error_after_event") is not None], key=lambda x: x[1])
            if after:
                t_ev, label = evs[0]
                nn_after = _metric(nn, "max_position_error_after_event") if nn else None
                s = (f"After the event on `{sc}` ({label} at t = {format_value(t_ev)} s) the smallest peak "
                     f"position error is `{after[0][0]}`'s ({format_value(after[0][1])} m)")
                if nn_after is not None and after[0][0] != "nn":
                    s += f"; `nn` peaks at {format_value(nn_after)} m"
                out.append(s + ".")
        # Lyapunov function
        for ctrl in ("nn", "nn-printed"):
            r = _find(rows, sc, ctrl)
            ly = r.get("lyapunov") if r else None
            if ly:
                verb = "falls" if ly["L_final"] < ly["L0"] else ("rises" if ly["L_final"] > ly["L0"] else "stays")
                out.append(f"On `{sc}`, L(t) of `{ctrl}` {verb} from {format_value(ly['L0'])} to "
                           f"{format_value(ly['L_final'])} (maximum {format_value(ly['L_max'])}); it grows on "
                           f"{ly['increase_fraction'] * 100:.1f} % of the steps (largest single-step growth "
                           f"{format_value(ly['max_increase'])}).")
    out += _ablation_findings(rows)
    return out


def _learning_sentence(sc: str, ln: Mapping) -> str:
    names, est, true, rel = ln["names"], ln["estimate"], ln["true"], ln["relative_error"]
    worst = max(rel) if rel else math.inf
    parts = ", ".join(f"{en} = {format_value(e)} against {n} = {format_value(t)}"
                      for en, e, t, n in zip(ln["estimate_names"], est, true, names))
    if worst <= 0.05:
        verdict = f"converge to the true base parameters within {worst * 100:.1f} %"
    else:
        verdict = f"do not converge to the true base parameters (largest error {worst * 100:.0f} %)"
    settle = "settled" if ln.get("settled") else "still moving over the last 10 % of the run"
    s = f"On `{sc}`, the weights of `nn` {verdict} at the end ({parts}); they are {settle}."
    be = ln.get("before_event")
    if be:
        rel_b = [abs(e - t) / abs(t) if t else math.inf for e, t in zip(be["estimate"], be["true"])]
        s += (f" Just before the event (t = {format_value(be['time'])} s) the largest error was "
              f"{max(rel_b) * 100:.0f} %.")
    return s


def _ablation_findings(rows) -> list[str]:
    out = []
    for sc in _scenario_order(rows):
        base = _find(rows, sc, "nn")
        b_iae = _metric(base, "iae_position")
        if b_iae is None:
            continue
        # (a)
        for variant, what in (("no-robust", "without the robust term"), ("Gamma=0", "with learning frozen (Gamma = 0)")):
            r = _find(rows, sc, "nn", variant)
            if r is None:
                continue
            v = _metric(r, "iae_position")
            if v is None:
                out.append(f"(a) On `{sc}`, `nn` {what} {_status_text(r)}.")
            else:
                out.append(f"(a) On `{sc}`, `nn` {what}: IAE {format_value(v)} m s ({_pct(v, b_iae)} against the "
                           "baseline).")
        # (b)
        for ctrl in ("nn", "nn-printed"):
            pts = []
            for r in rows:
                if r["scenario"] == sc and r["controller"] == ctrl and "gamma" in _tables_of(r):
                    g = _gamma_of(r)
                    pts.append((g, _metric(r, "iae_position"), r))
            pts.sort(key=lambda p: p[0])
            good = [(g, v) for g, v, _ in pts if v is not None]
            if len(good) >= 2:
                gbest, vbest = min(good, key=lambda p: p[1])
                vals = [v for _, v in good]
                trend = ("decreases" if all(x > y for x, y in zip(vals, vals[1:])) else
                         "increases" if all(x < y for x, y in zip(vals, vals[1:])) else "is not monotonic")
                s = (f"(b) On `{sc}`, the IAE of `{ctrl}` over Gamma = "
                     f"{', '.join(format_value(g) for g, _ in good)} I {trend} in Gamma; the lowest is "
                     f"{format_value(vbest)} m s at Gamma = {format_value(gbest)} I")
                failed = [f"Gamma = {format_value(g)} I {_status_text(r)}" for g, v, r in pts if v is None]
                if failed:
                    s += "; " + ", ".join(failed)
                out.append(s + ".")
        # (c)
        b_tv = _metric(base, "torque_variation_rate")
        for r in rows:
            if r["scenario"] == sc and r["controller"] == "nn" and r["variant"].startswith("tanh"):
                eps = r["settings"].get("epsilon")
                v, tv = _metric(r, "iae_position"), _metric(r, "torque_variation_rate")
                if v is None or tv is None or b_tv is None:
                    out.append(f"(c) On `{sc}`, tanh with eps = {format_value(eps)}: {_status_text(r)}.")
                    continue
                out.append(f"(c) On `{sc}`, tanh(e/eps) with eps = {format_value(eps)} instead of sign: torque "
                           f"variation {format_value(tv)} against {format_value(b_tv)} N m/s ({_pct(tv, b_tv)}), "
                           f"IAE {_pct(v, b_iae)}.")
        # (d)
        changes = []
        for r in rows:
            if r["scenario"] == sc and r["variant"] == "dt=0.01":
                b = _find(rows, sc, r["controller"])
                vb, vc = _metric(b, "iae_position"), _metric(r, "iae_position")
                if vb is not None and vc is not None:
                    changes.append((abs(_rel_change(vc, vb)), r["controller"], vc, vb))
                elif vb is not None:
                    changes.append((math.inf, r["controller"], None, vb))
        if changes:
            changes.sort(key=lambda c: -c[0])
            worst = changes[0]
            if worst[2] is None:
                s = f"(d) On `{sc}`, at dt = 1e-2 `{worst[1]}` does not complete (it does at dt = 1e-3)"
            else:
                s = (f"(d) On `{sc}`, going from dt = 1e-3 to 1e-2 changes the IAE by at most "
                     f"{worst[0] * 100:.2g} % (`{worst[1]}`: {format_value(worst[3])} -> {format_value(worst[2])} m s)")
            out.append(s + ".")
        z = _find(rows, sc, "nn", "zoh-100Hz")
        if z is not None:
            v = _metric(z, "iae_position")
            out.append(f"(d) On `{sc}`, `nn` with the control held at 100 Hz: " +
                       (f"IAE {format_value(v)} m s ({_pct(v, b_iae)})." if v is not None else _status_text(z) + "."))
        # (e)
        for ctrl in ("nn", "computed-torque"):
            b = _find(rows, sc, ctrl)
            vb = _metric(b, "iae_position")
            for variant, what in (("d=0.1", "with d = 0.1 m"), ("plant=com", "with the `com` model as the plant (d = 0)"),
                                  ("plant=com,d=0.1", "with the `com` model as the plant and d = 0.1 m")):
                r = _find(rows, sc, ctrl, variant)
                if r is None or vb is None:
                    continue
                v = _metric(r, "iae_position")
                out.append(f"(e) On `{sc}`, `{ctrl}` {what}: " +
                           (f"IAE {format_value(v)} m s ({_pct(v, vb)})." if v is not None else _status_text(r) + "."))
    return out


def _gamma_of(row) -> float:
    g = (row.get("settings") or {}).get("overrides", {}).get("gains.Gamma")
    return float(g[0]) if g else 1.0


# =========================================================================== the document


def _run_id(row) -> str:
    return _code(row["id"])


_TORQUE_METRICS = ("rms_wheel_torque", "torque_variation_rate")


def _no_torque(row) -> bool:
    """A run whose wheel torques are identically zero (the ideal-kinematic robot has none)."""
    return _metric(row, "rms_wheel_torque") == 0


def _metric_cells(rows: Sequence[Mapping], keys: Sequence[str], *, mark_best: bool = True) -> list[list[str]]:
    best = {}
    if mark_best:
        for k in keys:
            vals = [_metric(r, k) for r in rows if not (k in _TORQUE_METRICS and _no_torque(r)) and not implausible(r)]
            vals = [v for v in vals if v is not None]
            if len(vals) >= 2:
                best[k] = min(vals) if k in LOWER_IS_BETTER else max(vals)
    out = []
    for r in rows:
        cells = []
        for k in keys:
            v = _metric(r, k)
            if r["status"] != "ok":
                cells.append(r["status"])
            elif v is None:
                cells.append(DASH)
            else:
                s = format_value(v)
                cells.append(f"**{s}**" if k in best and v == best[k] and not implausible(r) else s)
        out.append(cells)
    return out


def _metrics_table(rows: Sequence[Mapping], *, label_col: str, labels: Sequence[str],
                   keys: Sequence[str] | None = None, mark_best: bool = True, caption: str = "") -> Table:
    keys = list(keys or [k for k, _ in METRIC_COLUMNS])
    heads = dict(METRIC_COLUMNS)
    header = ["run", label_col, "status", *[heads[k] for k in keys]]
    cells = _metric_cells(rows, keys, mark_best=mark_best)
    body = [[_run_id(r), lab, _status_text(r), *c] for r, lab, c in zip(rows, labels, cells)]
    return Table(header, body, "runs", ["id", "", "status", *[f"metrics.{k}" for k in keys]], caption)


def _fig(data: ReportData, key: str, caption: str) -> list[Block]:
    path = data.figures.get(key)
    return [Image(path, caption)] if path else []


def _title(data: ReportData) -> str:
    """The report's title: the paper's study, or the user's robot under the paper's controllers."""
    if data.model is None:
        return "Hu & Yang (2001): comparative study"
    return f"Robot `{data.model}`: comparative study of the Hu & Yang (2001) controllers"


def build_document(data: ReportData) -> list[Block]:
    """The report as blocks (see :func:`render_markdown`, :func:`render_html`)."""
    rows = data.rows
    B: list[Block] = []
    n_fail = sum(r["status"] != "ok" for r in rows)
    scen_names = _scenario_order(rows)
    controllers = list(dict.fromkeys(r["controller"] for r in rows if "main" in _tables_of(r)))
    B.append(Heading(1, _title(data) + (" (quick run)" if data.quick else "")))
    B.append(Heading(2, "Headlines"))
    heads = study_headlines(rows)
    B.append(Bullets(headline_items(heads) or ["No headline: the runs the rules need did not complete."]))
    # the first figure on the first screen: the first scenario's position errors, right after the headlines
    top_fig = _fig(data, f"{scen_names[0]}/overlay", f"{scen_names[0]}: position error of every controller (bounds "
                   "dashed grey), event marked") if scen_names else []
    B += top_fig
    B.append(Para(
        f"Generated by {_code(data.command or 'python -m toolbox study')} from {len(rows)} simulations "
        f"({len(scen_names)} scenarios, {len(controllers)} controllers plus ablations); "
        f"{n_fail} did not complete and are shown as such. Source hash {_code(data.source_hash[:16])}. "
        "Every number below is read from `metrics.json` in this directory; the headlines (chosen by the rules of "
        "`toolbox/report/headlines.py`) and the findings are generated from those numbers. Bounds "
        f"({', '.join(_code(c) for c in _bound_names())}: they use what no real controller has) are listed "
        "apart and never ranked with the controllers."))
    if data.quick:
        B.append(Para("**Quick run**: every scenario at dt = 1e-2 s with a reduced set of ablations. The full "
                      "study is `python -m toolbox study`."))
    sections = ["Headlines", "Findings", "Controllers", *[f"Scenario {s}" for s in scen_names], "Ablations", "Errata",
                "Stability checks", COST_HEADING, "Reproducibility", "Performance"]
    B.append(Para("Contents: " + " · ".join(f"[{s}](#{_slug(s)})" for s in sections)))

    # findings
    B.append(Heading(2, "Findings"))
    B += _ranking_blocks(rows, scen_names)
    found = findings(rows, data.scenarios)
    main_f = [f for f in found if not f.startswith("(")]
    abl_f = sorted((f for f in found if f.startswith("(")), key=lambda f: f[:3])  # stable: scenarios stay in order
    B.append(Heading(3, "Controllers compared"))
    B.append(Bullets(main_f or ["No run completed: no findings."]))
    if abl_f:
        B.append(Heading(3, "Ablations (a)-(e)"))
        B.append(Bullets(abl_f))

    # controllers
    B.append(Heading(2, "Controllers"))
    B.append(Bullets([f"{_code(c)}: {data.controllers.get(c) or 'no description in the registry'}"
                      for c in controllers]))

    # scenarios
    for sc in scen_names:
        info = data.scenarios.get(sc, {})
        B.append(Heading(2, f"Scenario {sc}"))
        main = _main_rows(rows, sc)
        dts = sorted({(r["settings"].get("overrides") or {}).get("dt", info.get("dt")) for r in main} - {None})
        if info.get("description") or dts:
            B.append(Para((info.get("description") or "") + " Horizon T = "
                          f"{format_value(info.get('T'))} s, integration step dt = "
                          f"{' / '.join(format_value(d) for d in dts)} s in the runs below"
                          + (f" (the scenario file's dt = {format_value(info.get('dt'))} s)"
                             if dts != [info.get('dt')] else "") + "."))
        B.append(Heading(3, f"{sc}: metrics"))
        ctrl_rows = [r for r in main if controller_kind(r) != "bound"]
        bound_rows = [r for r in main if controller_kind(r) == "bound"]
        table = _metrics_table(ctrl_rows, label_col="controller", labels=[r["controller"] for r in ctrl_rows],
                               caption="Best value per column in bold among the implementable controllers (lower "
                                       "is better for every column); the bounds follow in their own rows, not "
                                       "ranked.")
        if bound_rows:
            bt = _metrics_table(bound_rows, label_col="controller", mark_best=False,
                                labels=[f"{r['controller']} (bound)" for r in bound_rows])
            table.rows += bt.rows
        B.append(table)
        if not (top_fig and sc == scen_names[0]):  # the first scenario's is at the top of the report
            B += _fig(data, f"{sc}/overlay", f"{sc}: position error of every controller (bounds dashed grey), event "
                      "marked")
        if sc in data.animations:
            anim = data.animations[sc]
            if anim.endswith(".gif"):
                B.append(Image(anim, f"{sc}: every controller on the path (reference point red; robot not to scale)"))
            else:
                B.append(Para(f"Animation frames of every controller on this path: `{anim}/`."))
        B.append(Heading(3, f"{sc}: the paper's panels for each controller"))
        B.append(Para("A: reference path (solid) and robot path (dash-dot); B: tracking errors in X, Y and "
                      "orientation; C: linear and angular velocity; D: wheel torques (as in Figs 3-5)."))
        for r in main:
            if r["status"] == "failed":
                B.append(Para(f"`{r['id']}`: **failed**, no figure ({r.get('message', '')})."))
                continue
            cap = (f"{sc} / {r['controller']}" + (" (bound)" if controller_kind(r) == "bound" else "")
                   + ("" if r["status"] == "ok" else f" ({_status_text(r)})"))
            B += _fig(data, f"{sc}/{r['controller']}", cap)
        # learning
        learners = [r for r in main if r.get("learning")]
        B.append(Heading(3, f"{sc}: learning"))
        if learners:
            ln0 = learners[0]["learning"]
            B.append(Para(
                "The network weights W estimate phi = [m, I, m d^2] (the derivation's regressor for the `paper` "
                "model). With the regressor's second and third columns equal up to sign, only "
                f"{', '.join(ln0['names'])} are identifiable; the table compares "
                f"{', '.join(ln0['estimate_names'])} with them (after the payload change: its new values)."))
            header = ["run", "status"]
            cols = ["id", "status"]
            for j, (n, en) in enumerate(zip(ln0["names"], ln0["estimate_names"])):
                header += [f"true {n}", f"{en} (end)", f"rel. error {en}"]
                cols += [f"learning.true.{j}", f"learning.estimate.{j}", f"learning.relative_error.{j}"]
            header.append("settled")
            cols.append("learning.settled")
            body = []
            for r in learners:
                ln = r["learning"]
                row = [_run_id(r), _status_text(r)]
                for j in range(len(ln["names"])):
                    row += [format_value(ln["true"][j]), format_value(ln["estimate"][j]),
                            format_value(ln["relative_error"][j])]
                row.append(format_value(bool(ln["settled"])))
                body.append(row)
            B.append(Table(header, body, "runs", cols))
            B += _fig(data, f"{sc}/learning", f"{sc}: identifiable weight combinations against the true parameters")
        else:
            B.append(Para("No run with learned weights completed on this scenario."))
        # Lyapunov
        lys = [r for r in main if r.get("lyapunov") and r["controller"] in ("nn", "nn-printed")]
        B.append(Heading(3, f"{sc}: Lyapunov function L(t)"))
        if lys:
            header = ["run", "L(0)", "L(end)", "max L", "share of steps with L growing (by > 1e-6 max L)",
                      "largest growth"]
            cols = ["id", "lyapunov.L0", "lyapunov.L_final", "lyapunov.L_max", "lyapunov.increase_fraction",
                    "lyapunov.max_increase"]
            body = [[_run_id(r), *[format_value(r["lyapunov"][k]) for k in
                                   ("L0", "L_final", "L_max", "increase_fraction", "max_increase")]] for r in lys]
            B.append(Table(header, body, "runs", cols))
            B += _fig(data, f"{sc}/lyapunov", f"{sc}: L(t) of (31) for nn and nn-printed")
        else:
            B.append(Para("The simulator reported no L(t) for `nn` / `nn-printed` on this scenario."))

    # ablations
    B.append(Heading(2, "Ablations"))
    from toolbox.studies.study import TABLES  # noqa: PLC0415

    for tname in ("learning", "gamma", "robust", "step", "model"):
        trs = [(lab, r) for r in rows for t, lab in r.get("tables", []) if t == tname]
        if not trs:
            continue
        B.append(Heading(3, TABLES[tname]))
        B.append(Para(_ABLATION_TEXT[tname]))
        for sc in scen_names:
            sub = [(lab, r) for lab, r in trs if r["scenario"] == sc]
            if not sub:
                continue
            B.append(_metrics_table([r for _, r in sub], label_col="variant", labels=[lab for lab, _ in sub],
                                    caption=f"**{sc}** (best per column in bold)"))
        B += _fig(data, f"ablation/{tname}", TABLES[tname])

    # errata
    B.append(Heading(2, "Errata"))
    B += _errata_blocks(data)

    # Lyapunov verification and linearisation (other commands' reports)
    B.append(Heading(2, "Stability checks"))
    if "lyapunov" in data.links:
        B.append(Para(f"The numerical verification of L and L-dot along the closed loop (`python -m toolbox "
                      f"verify`) is in [{data.links['lyapunov']}]({data.links['lyapunov']})."))
    else:
        B.append(Para("No verification report found (`python -m toolbox verify --out reports/lyapunov` writes it; "
                      "`make study` runs both)."))
    if data.linearization:
        B.append(Heading(3, "Poles and damping of the linearised loops"))
        src = data.links.get("linearize")
        B.append(Para("From `python -m toolbox linearize` (exact Jacobians about the reference, damping by "
                      "`control.damp`)" + (f", full tables in [{src}]({src})" if src else "") +
                      ": per scenario and loop, over its sample times, the slowest pole's real part, the smallest "
                      "damping ratio and the range of natural frequencies."))
        header = ["loop", "samples", "slowest pole Re", "min damping", "wn min [rad/s]", "wn max [rad/s]",
                  "all stable"]
        cols = ["id", "samples", "max_real", "min_zeta", "wn_min", "wn_max", "stable"]
        body = [[_code(r["id"]), str(r["samples"]), format_value(r["max_real"]), format_value(r["min_zeta"]),
                 format_value(r["wn_min"]), format_value(r["wn_max"]), format_value(r["stable"])]
                for r in data.linearization]
        B.append(Table(header, body, "linearization", cols))
    elif "linearize" in data.links:
        B.append(Para(f"Poles and damping of the exactly linearised loops (`python -m toolbox linearize`): "
                      f"[{data.links['linearize']}]({data.links['linearize']})."))
    if "gains" in data.links:
        B.append(Para(f"The paper's gains against designed ones: [{data.links['gains']}]({data.links['gains']})."))

    # compute cost (measured by the bench, an input of the report: the study times nothing)
    B += _cost_blocks(data)

    # reproducibility
    B.append(Heading(2, "Reproducibility"))
    B.append(Para(f"Command: {_code(data.command)}"))
    B.append(Bullets([f"{k}: {_code(v)}" for k, v in data.versions.items() if k not in VOLATILE_VERSIONS]
                     + [f"source hash (SHA-256 of `toolbox/`, `derivation/` and the scenario files): "
                        f"{_code(data.source_hash)}"]
                     + ["the commit, the platform and the date of this run: `provenance.json` beside this "
                        "report (not tracked: it changes on every run, the files above do not)"]))
    B.append(Heading(3, "Values the paper leaves out, and the choices made"))
    items = []
    for sc in scen_names:
        info = data.scenarios.get(sc, {})
        items += [f"{_code(sc)} {c}" for c in info.get("choices", [])]
        items += [f"{_code(sc)} note: {n}" for n in info.get("notes", [])]
    items += [f"study: {c}" for c in _STUDY_CHOICES]
    items += [f"report: {n}" for n in data.notes]
    B.append(Bullets(items))
    B.append(Heading(3, "Scenario files"))
    for sc in scen_names:
        info = data.scenarios.get(sc, {})
        if info.get("toml"):
            B.append(Details(f"{sc}: {info.get('source') or sc + '.toml'}", [Code(info["toml"], "toml")]))

    # performance
    B.append(Heading(2, "Performance"))
    B.append(Para("Wall-clock times (per stage and per run; batched runs share their batch's time equally) and "
                  "the figure cache's statistics (`.cache/figures`, keyed by a hash of the results drawn and of "
                  "`toolbox/report/figures.py`) are measurements of one execution, not results: they are in "
                  "`provenance.json` beside this report, which is not tracked, so a rerun on an unchanged "
                  "checkout leaves this report byte-identical. Timings of the engines: `make bench` "
                  "(`reports/bench`, not part of `make study`)."))
    return B


COST_HEADING = "Compute cost per control step"
#: the tracking metric of the compute-cost comparison: the headlines' and the ranking's
COST_METRIC = "iae_position"


def compute_cost_points(rows: Sequence[Mapping], cost: Mapping) -> list[dict]:
    """One entry per row of the compute-cost document: its timing and counts, and the median over the
    scenarios of :data:`COST_METRIC` of the controller's main run (``None`` when no main run of it
    completed; ``completed`` of ``scenarios`` counted)."""
    scen = _scenario_order(rows)
    out = []
    for r in cost.get("rows", []):
        name = r["controller"]
        runs = [row for row in (_find(rows, sc, name) for sc in scen) if row is not None and "main" in _tables_of(row)]
        vals = [v for v in (_metric(row, COST_METRIC) for row in runs) if v is not None]
        vals.sort()
        med = None
        if vals:
            n = len(vals)
            med = vals[n // 2] if n % 2 else 0.5 * (vals[n // 2 - 1] + vals[n // 2])
        out.append({"controller": name, "kind": r.get("kind", "controller"), "engine": r.get("engine", ""),
                    **{k: r.get(k) for k in ("ns_median", "ns_p10", "ns_p90", "ns_min", "n_instructions", "flops")},
                    "metric": med, "completed": len(vals), "scenarios": len(runs)})
    return out


def _cost_measured(cost: Mapping) -> str:
    m = cost.get("machine") or {}
    load = m.get("loadavg") or {}
    return (f"measured {cost.get('measured')} on {m.get('cpu')} ({m.get('cpu_count')} CPUs), {m.get('gcc')}, "
            f"casadi {m.get('casadi')}, load average {load.get('before')} before / {load.get('after')} after")


def _cost_blocks(data: ReportData) -> list[Block]:
    B: list[Block] = [Heading(2, COST_HEADING)]
    cost = data.compute_cost
    if not cost:
        B.append(Para("No compute-cost measurement was given. `make bench` (or `python -m toolbox bench --only-cost "
                      "--out reports/bench`) measures every controller's cost per control step into "
                      "`reports/bench/compute-cost.json`; `python -m toolbox study --cost "
                      "reports/bench/compute-cost.json` (what `make study` passes when that file exists) adds the "
                      "table and the figure of tracking error against compute cost here. The study itself times "
                      "nothing, so this report regenerates byte for byte."))
        return B
    st = cost.get("settings") or {}
    B.append(Para(
        f"From the bench's `compute-cost.json` ({_cost_measured(cost)}). Step laws: the law alone (CasADi-generated "
        f"C, `{' '.join(st.get('cflags', []))}`), timed in a C loop of its own, {st.get('calls')} calls per sample, "
        f"{st.get('repeats')} samples, at the state of each controller's own run of `{st.get('scenario')}` at "
        f"t = {format_value(st.get('t_state'))} s; one control step is one evaluation of the law (continuous "
        "control evaluates it at each of the four RK4 stages of an integration step). Solver laws (NMPC): the solve "
        "time of each control step of a closed-loop run. The tracking error is the median over the scenarios of "
        "the IAE of the position error of the controller's main run (the metric of the headlines and of the "
        "ranking). Bounds use what no real controller has: they are drawn apart and not compared."))
    pts = compute_cost_points(data.rows, cost)
    header = ["controller", "kind", "engine", "ns per control step (median)", "p10 [ns]", "p90 [ns]", "min [ns]",
              "instructions", "flops", "median IAE [m s]", "scenarios completed"]
    cols = ["controller", "kind", "engine", "ns_median", "ns_p10", "ns_p90", "ns_min", "n_instructions", "flops",
            "", ""]
    body = [[_code(p["controller"]), p["kind"], p["engine"], *[format_value(p[k]) for k in
                                                              ("ns_median", "ns_p10", "ns_p90", "ns_min")],
             format_value(p["n_instructions"]), format_value(p["flops"]), format_value(p["metric"]),
             f"{p['completed']} of {p['scenarios']}" if p["scenarios"] else "not in this study"] for p in pts]
    B.append(Table(header, body, "compute-cost", cols))
    errors = cost.get("errors") or []
    if errors:
        B.append(Bullets([f"{_code(e.get('controller', '?'))}: not measured ({e.get('error', '')})" for e in errors]))
    B += _fig(data, "cost/tradeoff", f"Tracking error against compute cost per control step ({_cost_measured(cost)})")
    return B


def _cost_figure_job(data: ReportData):
    """The figure job of the compute-cost section (None without a measurement)."""
    from toolbox.report import figures  # noqa: PLC0415

    if not data.compute_cost:
        return None
    pts = [(p["controller"], p["ns_median"], p["metric"], p["kind"] == "bound")
           for p in compute_cost_points(data.rows, data.compute_cost)]
    return figures.FigureJob("cost/tradeoff", "compute-cost-tradeoff", figures.compute_cost_figure, (pts,),
                             {"measured": _cost_measured(data.compute_cost)})


def _bound_names() -> list[str]:
    from toolbox.model.controllers import controller_names  # noqa: PLC0415

    return list(controller_names("bound"))


def _ranking_blocks(rows: Sequence[Mapping], scen_names: Sequence[str]) -> list[Block]:
    """The ranking table: per scenario the implementable controllers by IAE (rank), then the
    bounds in their own rows (no rank)."""
    body = []
    for sc in scen_names:
        ctrl, bounds = ranking(rows, sc)
        body += [[_run_id(r), "controller", str(k), format_value(_metric(r, "iae_position"))]
                 for k, r in enumerate(ctrl, 1)]
        body += [[_run_id(r), "bound", DASH, format_value(_metric(r, "iae_position"))] for r in bounds]
    if not body:
        return []
    return [Heading(3, HEADINGS["ranking"]),
            Table(["run", "kind", "rank among controllers", "IAE [m s]"], body, "runs",
                  ["id", "kind", "", "metrics.iae_position"],
                  caption="Main runs that completed, per scenario: the implementable controllers ranked by the IAE "
                          "of the position error, then the bounds (`kind = bound` in the controller registry), which "
                          "are not ranked.")]


_ABLATION_TEXT = {
    "learning": "`nn` with the robust term k_d rho(e_c) removed (simulator option `robust='none'`; the derived "
                "cross-term cancellation stays), and with the learning rate set to zero (the weights stay at W0 = 0).",
    "gamma": "Learning rate Gamma = g I for g = 0, 1, 10, 100 with the derived learning law (`nn`) and the "
             "printed one (38) (`nn-printed`); g = 1 is the scenario's value.",
    "robust": "The robust term with sgn(e_c) (baseline) against the smooth tanh(e_c / eps): tracking error "
              "(IAE) against chattering (torque variation per second over the second half of the run).",
    "step": "Every controller integrated with dt = 1e-2 s beside the scenario's 1e-3 s, and `nn` integrated at "
            "1e-3 s with its control computed at 100 Hz and held in between (zero-order hold).",
    "model": "The mass-centre offset d = 0.1 m (plant and controller), and the `com` reading of the model "
             "(I about the mass centre) as the plant while the controller keeps the `paper` model, at d = 0 "
             "(where the two readings describe the same robot) and at d = 0.1 m.",
}

_STUDY_CHOICES = (
    "position error = distance between the reference point and the robot's point (x, y); IAE integrates it "
    "over the whole run (trapezoid rule)",
    "chattering is measured by the torque variation rate: total variation of both wheel torques per second "
    "over the second half of the run",
    "'without the robust term' removes the k_d rho(e_c) part of gamma (simulator option robust='none'); "
    "the derived kinematic cross-term cancellation of gamma stays",
    "learning frozen: Gamma = 0 (weights stay at W0 = 0)",
    "the Gamma sweep multiplies the identity of the weights' dimension: 0, 1, 10, 100",
    "tanh robust term: tanh(e_c / eps) with eps = 0.01 and 0.05",
    "zero-order hold: control computed every 0.01 s and held, plant integrated at the scenario's step",
    "a weight estimate counts as converged within 5 % of the true base parameter, and as settled when it "
    "moves by less than 1 % over the last 10 % of the run",
)

# What a non-matching printed entry would change in a simulation, and which runs of the
# study measure it: (equation, quantity) -> (what, [(run A, run B) pairs as (controller, variant)]).
# The numbers in the report's lines come from the runs; this table only says which runs.
_Pair = tuple[tuple[str, str], tuple[str, str]]
_ERRATA_MEASURES: dict[tuple[str, str], tuple[str, tuple[_Pair, ...]]] = {
    ("(38)", "Wdot"): ("the printed learning law (38) (sign of Wdot)",
                       ((("nn", "baseline"), ("nn-printed", "baseline")),)),
    ("(29)", "gamma"): ("the robust term as printed (k_1 e_5 / (k_3 k_3 v_r), k_d added to a vector)",
                        ((("nn-printed", "baseline"), ("nn-literal", "baseline")),)),
    ("(17)", "phi"): ("agrees with the derivation only at d = 0",
                      ((("nn", "baseline"), ("nn", "d=0.1")),)),
    ("(20)", "error dynamics"): ("agrees with the derivation only at d = 0",
                                 ((("nn", "baseline"), ("nn", "d=0.1")),)),
}
# an entry that matches for `paper` but not for `com` is the reading of I (which point it refers to)
_COM_READING = ("the `com` reading (I about the mass centre) differs from `paper` only at d != 0",
                ((("nn", "baseline"), ("nn", "plant=com")), (("nn", "d=0.1"), ("nn", "plant=com,d=0.1")),
                 (("computed-torque", "d=0.1"), ("computed-torque", "plant=com,d=0.1"))))
_PROOF_EQUATIONS = ("(31)", "(32)", "(33)", "(34)", "(35)", "(36)", "(37)")


def _run_label(controller: str, variant: str) -> str:
    return f"`{controller}`" + ("" if variant == "baseline" else f" ({variant})")


def _measured(data: ReportData, what: str, pairs) -> str:
    rows = data.rows
    parts = []
    for (ca, va), (cb, vb) in pairs:
        per = []
        for sc in _scenario_order(rows):
            ra, rb = _find(rows, sc, ca, va), _find(rows, sc, cb, vb)
            if ra is None or rb is None:
                continue
            a, b = _metric(ra, "iae_position"), _metric(rb, "iae_position")
            if a is not None and b is not None:
                per.append(f"{sc} {format_value(a)} -> {format_value(b)} m s ({_pct(b, a)})")
            else:
                bad = ra if a is None else rb
                per.append(f"{sc}: `{bad['id']}` {_status_text(bad)}")
        if per:
            parts.append(f"IAE {_run_label(ca, va)} -> {_run_label(cb, vb)}: " + "; ".join(per))
    if parts:
        return f"{what}. Measured: " + ". ".join(parts) + "."
    return f"{what}. The runs that measure it are not part of this study's plan."


def _errata_measure_line(data: ReportData, eq: str, qty: str, verdicts: Mapping[str, str]) -> str:
    if (eq, qty) in _ERRATA_MEASURES:
        return _measured(data, *_ERRATA_MEASURES[(eq, qty)])
    if verdicts.get("paper") == "matches" and verdicts.get("com", "matches") != "matches":
        return _measured(data, *_COM_READING)
    if eq in _PROOF_EQUATIONS:
        per = []
        for sc in _scenario_order(data.rows):
            for ctrl in ("nn", "nn-printed"):
                r = _find(data.rows, sc, ctrl)
                ly = r.get("lyapunov") if r else None
                if ly:
                    per.append(f"{sc} `{ctrl}` {ly['increase_fraction'] * 100:.1f} %")
        txt = ("a step of the stability argument, not an input of any simulation. What the study shows instead: "
               "the share of steps on which L(t) of (31) grows")
        return txt + (": " + "; ".join(per) + "." if per else " (no L(t) was reported).") + \
            (" The L-dot verification is in " + f"[{data.links['lyapunov']}]({data.links['lyapunov']})."
             if "lyapunov" in data.links else "")
    return "no plant or controller of the study uses the printed form (they use the derived functions); " \
           "not measured."


def _errata_blocks(data: ReportData) -> list[Block]:
    out: list[Block] = []
    if not data.errata:
        out.append(Para("No errata found (`python -m derivation` writes `reports/derivation/errata.json`; "
                        "`make study` runs it first)."))
        return out
    entries = [e for e in data.errata if isinstance(e, Mapping)]
    models = list(dict.fromkeys(str(e.get("model", "")) for e in entries))
    pairs = list(dict.fromkeys((str(e.get("equation", "")), str(e.get("quantity", ""))) for e in entries))
    by = {(str(e.get("equation", "")), str(e.get("quantity", "")), str(e.get("model", ""))): e for e in entries}
    link = data.links.get("errata")
    n_diff = sum(e.get("verdict") == "differs" for e in entries)
    where = f"[{link}]({link})" if link else "the derivation's `errata.json`"
    out.append(Para(f"Verdicts of the derivation (`python -m derivation`), computed, not typed in: "
                    f"{len(pairs)} printed entries, {n_diff} (entry, model) pairs `differs`; the printed and "
                    f"derived forms are in {where}. Explanations below are the `{models[0]}` model's "
                    "(shortened)."))
    header = ["eq.", "quantity", *[f"verdict `{m}`" if m else "verdict" for m in models], "explanation"]
    cols = ["equation", "quantity", *[f"verdict@{m}" for m in models], ""]
    body = []
    for eq, qty in pairs:
        cells = [eq, qty]
        for m in models:
            e = by.get((eq, qty, m))
            cells.append(str(e.get("verdict", "")) if e else DASH)
        first = next((by[(eq, qty, m)] for m in models if (eq, qty, m) in by), {})
        expl = " ".join(str(first.get("explanation", "")).split())
        cells.append(expl[:220] + ("…" if len(expl) > 220 else ""))
        body.append(cells)
    out.append(Table(header, body, "errata", cols))
    out.append(Heading(3, "What the non-matching entries change in simulation"))
    grouped: dict[str, list[str]] = {}
    for eq, qty in pairs:
        verdicts = {m: str(by[(eq, qty, m)].get("verdict")) for m in models if (eq, qty, m) in by}
        if all(v == "matches" for v in verdicts.values()):
            continue
        measured = (eq, qty) in _ERRATA_MEASURES or (verdicts.get("paper") == "matches"
                                                     and verdicts.get("com", "matches") != "matches")
        if not any(v == "differs" for v in verdicts.values()) and not measured:
            continue  # inconsistent / holds-only-if entries are listed when the study measures them
        vtxt = ", ".join(f"{m}: {v}" for m, v in verdicts.items())
        grouped.setdefault(_errata_measure_line(data, eq, qty, verdicts), []).append(f"{eq} {qty} ({vtxt})")
    lines = [("; ".join(entries) + ": " + text) for text, entries in grouped.items()]
    out.append(Bullets(lines or ["Every printed entry matches the derivation."]))
    return out


# =========================================================================== files


def metrics_csv(rows: Sequence[Mapping]) -> str:
    """One CSV line per run (settings and metrics flattened; lists joined by ';'; no wall times:
    they are in ``provenance.json``)."""
    flat = []
    for r in rows:
        d = {"id": r["id"], "scenario": r["scenario"], "controller": r["controller"], "variant": r["variant"],
             "status": r["status"], "message": r.get("message", "")}
        for k, v in r["settings"].items():
            d[f"settings.{k}"] = jsonio.dumps(v, indent=None, sort_keys=True) if isinstance(v, (dict, list)) else v
        for k, v in (r.get("metrics") or {}).items():
            d[f"metrics.{k}"] = ";".join(repr(x) for x in v) if isinstance(v, list) else v
        flat.append(d)
    cols = list(dict.fromkeys(k for d in flat for k in d))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for d in flat:
        w.writerow({k: ("" if d.get(k) is None else d.get(k)) for k in cols})
    return buf.getvalue()


#: what ``write_report`` owns in its folder (everything else there is left alone)
REPORT_FILES = ("report.md", "report.html", "metrics.json", "metrics.csv", "provenance.json")
#: the files of a report that a rerun on an unchanged checkout reproduces byte for byte (with ``figures/``);
#: ``provenance.json`` holds what changes (commit, platform, date, timings, cache statistics) and is not tracked
DETERMINISTIC_FILES = ("report.md", "report.html", "metrics.json", "metrics.csv")
REPORT_DIRS = ("figures", "animations")


def report_outputs(out: str | os.PathLike, *, flag: str = "--out"):
    """The :class:`~toolbox.core.outputs.OutputSet` of a study report in ``out`` (check it
    before running the study: ``report_outputs(out).check()``)."""
    from toolbox.core.outputs import OutputSet  # noqa: PLC0415

    return OutputSet(out, files=REPORT_FILES, subdirs=REPORT_DIRS, flag=flag)


def relative_links(out: str | os.PathLike, documents: Mapping[str, str | os.PathLike | None]) -> dict[str, str]:
    """{name: path of ``document`` relative to the folder ``out``} for the documents that exist."""
    base = Path(out).absolute()
    links = {}
    for name, doc in documents.items():
        if doc is not None and Path(doc).is_file():
            links[name] = Path(os.path.relpath(Path(doc).absolute(), base)).as_posix()
    return links


def write_report(study, out, *, command: str = "", animate: bool = False, workers: int = 2,
                 errata: Sequence[Mapping] | str | os.PathLike | None = None,
                 linearization: Sequence[Mapping] | str | os.PathLike | None = None,
                 links: Mapping[str, str | os.PathLike | None] | None = None,
                 compute_cost: Mapping | str | os.PathLike | None = None,
                 progress: bool = True, started: float | None = None,
                 figure_cache: str | Path | bool | None = True,
                 _fail_after: str | None = None) -> ReportData:
    """Figures, report.md, report.html, metrics.json, metrics.csv, provenance.json (and GIFs
    with ``animate``) for ``study`` in ``out`` -- a folder path or a checked
    :func:`report_outputs` -- written as one set (:class:`toolbox.core.outputs.OutputSet`:
    only these names are created or replaced, ``figures/`` as a unit; other files in
    ``out`` are left alone; a failure leaves the previous report complete).

    ``errata``, ``linearization``: see :func:`report_data` (data or file paths; nothing is
    read from the source tree).  ``links``: {name: path} of the other commands' documents
    (``errata`` -> errata.md, ``lyapunov`` -> verify.md, ``linearize`` -> linearization.md,
    ``gains`` -> gains.md); those that exist are linked relative to ``out``.
    ``compute_cost``: the bench's ``compute-cost.json`` (document or path; :func:`load_compute_cost`).
    ``started``: the ``time.perf_counter()`` at the start of the whole command, for the
    "total" time.  ``figure_cache``: see :func:`toolbox.report.figures.render_jobs`
    (True: ``.cache/figures``).

    ``_fail_after`` (tests only) raises after the named stage to check that a crash
    leaves the previous report in place."""
    from toolbox.core.outputs import OutputSet  # noqa: PLC0415
    from toolbox.report import figures  # noqa: PLC0415 - matplotlib is imported only when writing

    outputs = out if isinstance(out, OutputSet) else report_outputs(out)
    outputs.check()
    data = report_data(study, command=command, errata=errata, links=relative_links(outputs.out, links or {}),
                       linearization=linearization, compute_cost=compute_cost)

    with outputs.staging() as stage:
        tmp = stage.root
        t0 = time.perf_counter()
        stats: dict = {}
        jobs = figures.study_figure_jobs(study)
        cost_job = _cost_figure_job(data)
        if cost_job is not None:
            jobs.append(cost_job)
        data.figures, errors = figures.render_jobs(jobs, stage.mkdir("figures"),
                                                   workers=workers, progress=progress, cache=figure_cache,
                                                   stats=stats)
        data.notes += errors
        data.figure_stats = stats
        if _fail_after == "figures":
            raise RuntimeError("injected failure after figures")
        data.timings["figures"] = time.perf_counter() - t0
        if animate:
            t1 = time.perf_counter()
            from toolbox.report import animate as anim  # noqa: PLC0415

            data.animations, notes = anim.render_animations(study, stage.mkdir("animations"))
            data.notes += notes
            data.timings["animations"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        if started is not None:
            data.timings["total"] = t2 - started
        blocks = build_document(data)
        stage.write_text("report.md", render_markdown(blocks))
        page = render_html(blocks, title="Hu & Yang comparative study" if data.model is None
                           else f"{data.model}: comparative study",
                           image_loader=lambda rel: (tmp / rel).read_bytes())
        stage.write_text("report.html", page)
        if _fail_after == "report":
            raise RuntimeError("injected failure after report.md")
        data.timings["report"] = time.perf_counter() - t2
        stage.write_json("metrics.json", data.metrics_json())
        stage.write_text("metrics.csv", metrics_csv(data.rows))
        stage.write_json("provenance.json", data.provenance_json())
    return data
