"""The one output writer (toolbox.core.outputs.OutputSet) and the one JSON convention (toolbox.core.jsonio).

Regression tests of issue 10, defect 1 (data loss): a command may only create or replace the
files it owns, as a set; user files in DIR survive; ``--out`` naming a file, ``""``, a device
or a place below a file is a usage error before anything is written; a failure while writing
leaves the previous set complete and no temporary folder behind.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from toolbox.core import jsonio
from toolbox.core import outputs as O
from toolbox.core.outputs import OutputSet
from toolbox.errors import UsageError


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _write_set(out, version: str, **kw):
    os_ = OutputSet(out, files=("report.md", "metrics.json"), subdirs=("figures",), **kw)
    with os_.staging() as st:
        st.write_text("report.md", f"report {version}")
        st.write_json("metrics.json", {"version": version})
        st.write_text(f"figures/{version}.png", version)
    return os_


# --------------------------------------------------------------------------- checks before computing

@pytest.mark.parametrize("case", ["empty", "blank", "file", "below-file", "dev-null", "proc"])
def test_unusable_out_is_a_usage_error_naming_the_flag(tmp_path, case):
    (tmp_path / "a-file").write_text("user data")
    raw, reason = {
        "empty": ("", "empty path"),
        "blank": ("   ", "empty path"),
        "file": (str(tmp_path / "a-file"), "existing file"),
        "below-file": (str(tmp_path / "a-file" / "sub"), "is a file, not a directory"),
        "dev-null": ("/dev/null", "not a directory"),
        "proc": ("/proc/nhbot-no-such/out", "cannot write"),
    }[case]
    problems = OutputSet(raw, files=("x.md",), flag="--out").problems()
    assert len(problems) == 1 and problems[0].startswith("--out") and reason in problems[0], problems
    with pytest.raises(UsageError):
        OutputSet(raw, files=("x.md",)).check()
    assert (tmp_path / "a-file").read_text() == "user data"  # untouched, not moved to .a-file.old-*
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


def test_an_owned_name_taken_by_the_wrong_kind_is_reported(tmp_path):
    (tmp_path / "report.md").mkdir()
    (tmp_path / "figures").write_text("not a folder")
    problems = OutputSet(tmp_path, files=("report.md",), subdirs=("figures",)).problems()
    assert len(problems) == 2 and "report.md is a folder" in problems[0] and "figures is a file" in problems[1]


def test_check_creates_nothing(tmp_path):
    out = tmp_path / "new" / "deep"
    assert OutputSet(out, files=("a",)).problems() == []
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- only the owned names

def test_user_files_survive_and_owned_names_are_replaced(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    (out / ".git").mkdir()
    (out / ".git" / "HEAD").write_text("ref: refs/heads/main")
    (out / "other").mkdir()
    (out / "other" / "data.csv").write_text("1,2")
    _write_set(out, "v1")
    _write_set(out, "v2")
    tree = _tree(out)
    assert tree == {".git/HEAD": b"ref: refs/heads/main", "figures/v2.png": b"v2", "metrics.json": b'{\n "version": "v2"\n}\n',
                    "notes.txt": b"mine", "other/data.csv": b"1,2", "report.md": b"report v2"}
    # the figures folder is replaced as a unit (v1.png is gone), nothing else was
    assert not [p for p in out.iterdir() if p.name.startswith(".tmp-")]


def test_out_dot_in_a_checkout_keeps_everything_but_the_commands_files(tmp_path, monkeypatch):
    for rel in (".git/config", "README.md", "toolbox/__init__.py", "reports/x/report.md"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(rel)
    before = _tree(tmp_path)
    monkeypatch.chdir(tmp_path)
    _write_set(".", "v1")
    after = _tree(tmp_path)
    assert {k: v for k, v in after.items() if k in before} == before
    assert set(after) - set(before) == {"report.md", "metrics.json", "figures/v1.png"} - set(before)


def test_a_missing_out_is_created_with_ordinary_modes(tmp_path):
    old = os.umask(0o077)
    try:
        _write_set(tmp_path / "a" / "b", "v1")
    finally:
        os.umask(old)
    out = tmp_path / "a" / "b"
    assert (out / "report.md").stat().st_mode & 0o777 == 0o644
    assert (out / "figures" / "v1.png").stat().st_mode & 0o777 == 0o644
    assert (out / "figures").stat().st_mode & 0o777 == 0o755
    assert out.stat().st_mode & 0o777 == 0o755 and (tmp_path / "a").stat().st_mode & 0o777 == 0o755


def test_stage_refuses_names_the_command_does_not_own(tmp_path):
    os_ = OutputSet(tmp_path, files=("a.md", "L_*.png"))
    with pytest.raises(ValueError, match="not an output this command owns"):
        with os_.staging() as st:
            st.write_text("notes.txt", "x")
    with pytest.raises(ValueError):
        with os_.staging() as st:
            st.write_text("../escape.md", "x")
    with os_.staging() as st:
        st.write_text("L_line.png", "ok")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["L_line.png"]


# --------------------------------------------------------------------------- failures while writing

def test_a_failure_on_the_second_move_leaves_the_previous_set_complete(tmp_path, monkeypatch):
    out = tmp_path / "out"
    _write_set(out, "v1")
    (out / "notes.txt").write_text("mine")
    before = _tree(out)
    real = os.replace
    calls = []

    def failing(src, dst):
        calls.append(dst)
        if len(calls) == 2:
            raise OSError(28, "No space left on device", str(dst))
        return real(src, dst)

    monkeypatch.setattr(O.os, "replace", failing)
    with pytest.raises(UsageError) as info:
        _write_set(out, "v2")
    monkeypatch.setattr(O.os, "replace", real)
    assert len(calls) >= 2
    msg = str(info.value)
    assert "--out" in msg and "No space left on device" in msg and str(out) in msg and "unchanged" in msg
    assert _tree(out) == before  # all old: the names already moved were put back
    assert not [p for p in out.iterdir() if p.name.startswith(".tmp-")]


@pytest.mark.parametrize("fail_at", [1, 2, 3])
def test_every_failure_point_gives_all_old(tmp_path, monkeypatch, fail_at):
    out = tmp_path / "out"
    _write_set(out, "v1")
    before = _tree(out)
    real = os.replace
    n = [0]

    def failing(src, dst):
        n[0] += 1
        if n[0] == fail_at:
            raise PermissionError(13, "Permission denied", str(dst))
        return real(src, dst)

    monkeypatch.setattr(O.os, "replace", failing)
    with pytest.raises(UsageError, match="Permission denied"):
        _write_set(out, "v2")
    monkeypatch.setattr(O.os, "replace", real)
    assert _tree(out) == before


def test_an_internal_error_while_staging_propagates_unchanged(tmp_path):
    out = tmp_path / "out"
    _write_set(out, "v1")
    before = _tree(out)
    os_ = OutputSet(out, files=("report.md",))
    with pytest.raises(ZeroDivisionError):
        with os_.staging() as st:
            st.write_text("report.md", "half")
            1 / 0  # noqa: B018 - a bug inside the block is not "bad input"
    assert _tree(out) == before and not [p for p in out.iterdir() if p.name.startswith(".tmp-")]


def test_a_failed_first_run_leaves_no_empty_folder(tmp_path):
    out = tmp_path / "a" / "b"
    with pytest.raises(RuntimeError):
        with OutputSet(out, files=("x",)).staging() as st:
            st.write_text("x", "1")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_stale_temporaries_of_a_killed_run_are_collected(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    import json
    import subprocess
    import sys

    from toolbox.core.atomic import MARKER, make_temp_dir

    stale = make_temp_dir(out, "out")  # the staging folder of a killed run
    (stale / "report.md").write_text("half")
    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout)
    mark = json.loads((stale / MARKER).read_text())
    (stale / MARKER).write_text(json.dumps({**mark, "pid": dead, "start": None}))
    _write_set(out, "v1")
    assert not stale.exists()


# --------------------------------------------------------------------------- JSON convention

def test_non_finite_numbers_are_null_and_the_output_is_strict_json():
    doc = {"nan": float("nan"), "inf": math.inf, "ninf": -math.inf, "np": np.float64("nan"),
           "arr": np.array([1.0, np.inf, 2.5]), "i": np.int64(3), "b": np.bool_(True)}
    text = jsonio.dumps(doc)
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"nan": None, "inf": None, "ninf": None, "np": None, "arr": [1.0, None, 2.5],
                                "i": 3, "b": True}
    with pytest.raises(ValueError):
        jsonio.loads('{"x": NaN}')


def test_the_converter_knows_the_toolbox_types():
    @dataclasses.dataclass
    class D:
        a: float
        p: Path

    got = jsonio.to_jsonable({"d": D(1.5, Path("x/y")), "c": complex(1, -2), "s": {3, 1, 2}, "t": (1, 2),
                              1: "int key", None: "none key"})
    assert got == {"d": {"a": 1.5, "p": "x/y"}, "c": [1.0, -2.0], "s": [1, 2, 3], "t": [1, 2], "1": "int key",
                   "null": "none key"}
    with pytest.raises(TypeError, match="not JSON-able"):
        jsonio.to_jsonable({"x": object()})


def test_plain_documents_are_byte_identical_to_json_dumps():
    doc = {"runs": [{"x": 0.1 + 0.2, "y": 1e-300, "z": [1, 2.5, -0.0], "s": "é"}], "ok": True, "n": None}
    assert jsonio.dumps(doc, indent=1) == json.dumps(doc, indent=1)


def test_the_committed_reports_are_unchanged_by_the_convention():
    """Every committed JSON report is plain and finite: re-encoding it changes no byte."""
    root = Path(__file__).resolve().parents[1] / "reports"
    for path in sorted(root.glob("*/*.json")):
        text = path.read_text(encoding="utf-8")
        data = json.loads(text)
        indent = 2 if text.startswith("{\n  \"") or text.startswith("[\n  ") else 1
        assert jsonio.dumps(data, indent=indent) + "\n" == text, path
