"""Command-line contract of issue 10 (defects 1, 4 and 7): every command that writes checks
``--out`` before computing, writes only its own files, reports every flag problem at once
(exit 2), and shows an internal bug as a traceback with exit 1, not as bad input.
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from toolbox.__main__ import main

ROOT = Path(__file__).resolve().parents[1]

#: the quickest real invocation of every command that writes (argv without --out)
FAST = {
    "simulate": ["simulate", "--scenario", "line", "--controller", "nn", "--set", "dt=0.01"],
    "study": ["study", "--quick", "--scenario", "line", "--controller", "nn", "--workers", "1", "--quiet",
              "--no-figure-cache"],
    "verify": ["verify", "--samples", "2000", "--starts", "1", "--controller", "nn", "--no-trajectories",
               "--quiet"],
    "linearize": ["linearize", "--scenario", "line", "--loop", "kinematic", "--robust", "none", "--samples", "1",
                  "--lap-samples", "2"],
    "bench": ["bench", "--repeats", "1", "--slow-repeats", "1", "--batch-runs", "2", "--numpy-horizon", "0.05",
              "--pc-horizon", "0.05", "--no-profile", "--quiet"],
    "codegen": ["codegen", "--controller", "nn"],
}
#: the function each command computes with: must not be reached when --out is unusable
COMPUTE = {
    "simulate": ("toolbox.sim.simulate", "simulate"),
    "study": ("toolbox.studies.study", "run_study"),
    "verify": ("toolbox.analysis.verify", "run_verify"),
    "linearize": ("toolbox.design.linearize", "scenario_poles"),
    "bench": ("toolbox.studies.bench", "run_bench"),
    "codegen": ("toolbox.cli.codegen", "law_function"),
}
#: files each command owns (a subset is enough to check they were written)
OWNS = {"simulate": {"metrics.json", "result.npz"}, "study": {"report.md", "report.html", "metrics.json",
                                                              "metrics.csv", "figures", "provenance.json"},
        "verify": {"verify.json", "verify.md", "region_checks.png", "provenance.json"},
        "linearize": {"linearization.json", "linearization.md"}, "bench": {"bench.json", "bench.md"},
        "codegen": {"paper_nn_law.c", "paper_nn_law.h", "README.txt"}}


def run(argv, capsys) -> tuple[int, str, str]:
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def _bad_outs(tmp_path: Path) -> dict[str, tuple[str, str]]:
    (tmp_path / "a-file").write_text("user data")
    return {"file": (str(tmp_path / "a-file"), "existing file"),
            "empty": ("", "empty path"),
            "dev-null": ("/dev/null", "not a directory"),
            "below-a-file": (str(tmp_path / "a-file" / "sub"), "is a file, not a directory")}


def _user_files(out: Path) -> dict[str, bytes]:
    out.mkdir(parents=True, exist_ok=True)
    files = {"notes.txt": b"the user's notes", "data/run1.csv": b"1,2,3", ".git/HEAD": b"ref: refs/heads/main"}
    for rel, data in files.items():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_bytes(data)
    return files


# --------------------------------------------------------------------------- --out checked first

@pytest.mark.parametrize("command", sorted(FAST))
@pytest.mark.parametrize("case", ["file", "empty", "dev-null", "below-a-file"])
def test_unusable_out_is_exit_2_before_any_computation(tmp_path, capsys, monkeypatch, command, case):
    import importlib

    module, name = COMPUTE[command]

    def must_not_run(*a, **k):
        raise AssertionError(f"{command} computed before checking --out")

    monkeypatch.setattr(importlib.import_module(module), name, must_not_run)
    raw, reason = _bad_outs(tmp_path)[case]
    t0 = time.perf_counter()
    code, _, err = run([*FAST[command], "--out", raw], capsys)
    assert code == 2, err
    assert "--out" in err and reason in err and "Traceback" not in err
    assert time.perf_counter() - t0 < 30  # nothing was computed (the compute function would raise)
    assert (tmp_path / "a-file").read_text() == "user data"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]  # no .a-file.old-*, nothing created


def test_derivation_checks_out_and_jobs_first(tmp_path):
    (tmp_path / "a-file").write_text("x")
    proc = subprocess.run([sys.executable, "-m", "derivation", "--out", str(tmp_path / "a-file"), "--jobs", "0",
                           "--model", "nope"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr
    assert "--jobs must be between 1 and" in err and "'nope'" in err and "existing file" in err
    assert "Traceback" not in err


# --------------------------------------------------------------------------- user files survive

@pytest.mark.slow
@pytest.mark.parametrize("command", sorted(FAST))
def test_user_files_in_out_survive(tmp_path, capsys, command):
    out = tmp_path / "out"
    mine = _user_files(out)
    for _ in range(2):  # the second run replaces the command's own files
        code, _, err = run([*FAST[command], "--out", out], capsys)
        assert code == 0, err
    for rel, data in mine.items():
        assert (out / rel).read_bytes() == data, rel
    names = {p.name for p in out.iterdir()}
    assert OWNS[command] <= names, names
    assert not [n for n in names if n.startswith(".tmp-")]
    assert names - OWNS[command] - {"notes.txt", "data", ".git"} <= {"L_line.png", "region_layer_1.png",
                                                                      "region_layer_2.png", "region_layer_3.png",
                                                                      "region_layer_4.png"}


@pytest.mark.slow
def test_derivation_leaves_user_files_alone(tmp_path):
    out = tmp_path / "derivation"
    mine = _user_files(out)
    proc = subprocess.run([sys.executable, "-m", "derivation", "--model", "paper", "--jobs", "1", "--quiet",
                           "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    for rel, data in mine.items():
        assert (out / rel).read_bytes() == data
    assert {"derived.json", "errata.json", "errata.md", "derivation.md"} <= {p.name for p in out.iterdir()}


def test_simulate_out_dot_in_a_checkout_keeps_the_checkout(tmp_path, capsys, monkeypatch):
    mine = _user_files(tmp_path)
    (tmp_path / "reports").mkdir()
    (tmp_path / "reports" / "keep.md").write_text("committed report")
    monkeypatch.chdir(tmp_path)
    code, _, err = run([*FAST["simulate"], "--out", "."], capsys)
    assert code == 0, err
    for rel, data in mine.items():
        assert (tmp_path / rel).read_bytes() == data
    assert (tmp_path / "reports" / "keep.md").read_text() == "committed report"
    assert {p.name for p in tmp_path.iterdir()} == {"notes.txt", "data", ".git", "reports", "metrics.json",
                                                    "result.npz"}


# --------------------------------------------------------------------------- a failure while writing

def test_simulate_failure_while_writing_keeps_the_previous_pair(tmp_path, capsys, monkeypatch):
    from toolbox.core import outputs as O

    out = tmp_path / "run"
    code, _, err = run([*FAST["simulate"], "--out", out], capsys)
    assert code == 0, err
    before = {n: (out / n).read_bytes() for n in ("metrics.json", "result.npz")}
    real = os.replace
    calls = []

    def failing(src, dst):
        calls.append(Path(dst).name)
        if len(calls) == 2:  # result.npz moved, metrics.json fails
            raise OSError(28, "No space left on device", str(dst))
        return real(src, dst)

    monkeypatch.setattr(O.os, "replace", failing)
    code, _, err = run(["simulate", "--scenario", "line", "--controller", "nn", "--set", "dt=0.02", "--out", out],
                       capsys)
    assert code == 2 and "No space left on device" in err and "Traceback" not in err
    assert calls[:2] == ["result.npz", "metrics.json"]
    assert {n: (out / n).read_bytes() for n in before} == before  # the old pair, complete
    doc = json.loads(before["metrics.json"])
    assert doc["result"]["sha256"] == hashlib.sha256(before["result.npz"]).hexdigest()  # the pair is linked


# --------------------------------------------------------------------------- every problem at once

@pytest.mark.parametrize("argv, expected", [
    (["bench", "--repeats", "0", "--batch-runs", "1e9", "--pc-horizon", "1e300", "--threads", "100000"],
     ["--repeats must be >= 1", "--batch-runs must be <= ", "--pc-horizon must be <= ", "--threads must be <= "]),
    (["verify", "--seed", "-5", "--samples", "1e9", "--threads", "1e6", "--starts", "-1"],
     ["--seed must be >= 0", "--samples must be <= ", "--threads must be <= ", "--starts must be >= 0"]),
    (["study", "--workers", "0", "--scenario", "nosuch", "--controller", "pid"],
     ["--workers must be >= 1", "unknown scenario 'nosuch'", "unknown controller 'pid'"]),
    (["study", "--scenario", ","], ["--scenario: empty selection"]),
    (["study", "--errata", "/no/such/errata.json", "--sim-workers", "1000"],
     ["--errata '/no/such/errata.json': no such file", "--sim-workers must be <= "]),
    (["simulate", "--scenario", "nosuch", "--controller", "nn", "--set", "foo=1"],
     ["unknown scenario 'nosuch'", "--set: unknown key foo"]),
    (["simulate", "--scenario", "line", "--controller", "nn", "--dt", "0.01", "--set", "dt=0.02"],
     ["--dt 0.01 and --set dt=0.02 both set the step"]),
    (["linearize", "--samples", "0", "--lap-samples", "1e9", "--scenario", "nosuch"],
     ["--samples must be >= 1", "--lap-samples must be <= ", "unknown scenario 'nosuch'"]),
    (["codegen", "--controller", "pid", "--basename", "1bad", "--out", "/dev/null"],
     ["unknown controller 'pid'", "--basename must be a C identifier", "--out /dev/null"]),
])
def test_flag_problems_are_named_at_once(tmp_path, capsys, argv, expected):
    if "--out" not in argv:
        argv = [*argv, "--out", str(tmp_path / "out")]
    code, _, err = run(argv, capsys)
    assert code == 2, err
    assert "Traceback" not in err
    for text in expected:
        assert text in err, (text, err)
    assert not (tmp_path / "out").exists()


def test_study_empty_selection_does_not_run_everything(tmp_path, capsys, monkeypatch):
    import toolbox.studies.study as S

    monkeypatch.setattr(S, "run_study", lambda *a, **k: pytest.fail("ran a study for an empty selection"))
    code, _, err = run(["study", "--scenario", ",", "--controller", " ", "--out", tmp_path / "o"], capsys)
    assert code == 2 and "--scenario: empty selection" in err and "--controller: empty selection" in err


# --------------------------------------------------------------------------- internal bugs are not bad input

@pytest.mark.parametrize("exc", [RuntimeError("engine exploded"), ValueError("an internal ValueError"),
                                 KeyError("missing")])
def test_an_internal_exception_is_exit_1_with_a_traceback(tmp_path, capsys, monkeypatch, exc):
    import toolbox.sim.simulate as sim

    def broken(**kw):
        raise exc

    monkeypatch.setattr(sim, "simulate", broken)
    code, _, err = run([*FAST["simulate"], "--out", tmp_path / "o"], capsys)
    assert code == 1
    assert "Traceback" in err and type(exc).__name__ in err and "internal error" in err
    assert not (tmp_path / "o").exists()


def test_verify_with_a_scenario_file_writes_its_figures(tmp_path, capsys):
    """Defect 4: ``verify --scenario PATH.toml`` crashed writing ``L_<path>.png``."""
    toml = tmp_path / "my line.toml"
    toml.write_text((ROOT / "toolbox" / "scenarios" / "line.toml").read_text())
    out = tmp_path / "out"
    code, _, err = run(["verify", "--no-region", "--controller", "nn", "--scenario", toml, "--quiet", "--out", out],
                       capsys)
    assert code == 0, err
    # a name from a file is data (toolbox.core.names.file_stem): a slug, plus a digest when it was not safe
    (png,) = out.glob("L_my_line*.png")
    assert png.name != "L_my_line.png" and " " not in png.name
    assert f"![{png.name}]({png.name})" in (out / "verify.md").read_text()


# --------------------------------------------------------------------------- report inputs are arguments

def test_study_inputs_default_next_to_out_never_from_the_source_tree(tmp_path):
    import argparse

    from toolbox.cli.args import Checks
    from toolbox.cli.study import resolve_inputs

    args = argparse.Namespace(out=str(tmp_path / "paper-study"), errata=None, linearization=None,
                              verify_report=None)
    checks = Checks()
    assert resolve_inputs(args, checks) == {"--errata": None, "--linearization": None, "--verify-report": None}
    for rel in ("derivation/errata.json", "control/linearization.json", "lyapunov/verify.md"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("{}")
    got = resolve_inputs(args, checks)
    assert got == {"--errata": tmp_path / "derivation/errata.json",
                   "--linearization": tmp_path / "control/linearization.json",
                   "--verify-report": tmp_path / "lyapunov/verify.md"}
    args.errata = "none"
    assert resolve_inputs(args, checks)["--errata"] is None and not checks.problems


def test_report_data_reads_no_errata_unless_given(tmp_path):
    """The committed reports/derivation/errata.json exists, but the report only uses what it is given."""
    from tests.test_report import ERRATA, small_study
    from toolbox.report.study import report_data

    assert (ROOT / "reports" / "derivation" / "errata.json").is_file()
    study = small_study()
    assert report_data(study).errata is None
    path = tmp_path / "errata.json"
    path.write_text(json.dumps(ERRATA))
    data = report_data(study, errata=path)
    assert data.errata == ERRATA and data.errata_source == str(path)


# --------------------------------------------------------------------------- derivation workers

def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    return [int(x) for x in out]


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie is dead, only not yet reaped
    except FileNotFoundError:
        return False


def _start_derivation(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "derivation", "--out", str(tmp_path / "d"), "--jobs", "2"],
                            cwd=ROOT, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.time() + 60
    kids: list[int] = []
    while time.time() < deadline and len(kids) < 2:
        time.sleep(0.2)
        kids = _children(proc.pid)
    assert len(kids) == 2, "the workers did not start"
    time.sleep(1.0)  # the workers are deriving
    return proc, kids


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_derivation_workers_do_not_outlive_a_killed_parent(tmp_path):
    proc, kids = _start_derivation(tmp_path)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    deadline = time.time() + 3
    while time.time() < deadline and any(_running(k) for k in kids):
        time.sleep(0.05)
    assert not [k for k in kids if _running(k)], "workers still running after their parent was killed"
    assert not (tmp_path / "d").exists()


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_derivation_ctrl_c_stops_quickly_with_one_line(tmp_path):
    proc, kids = _start_derivation(tmp_path)
    t0 = time.perf_counter()
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: the whole foreground process group
    _, err = proc.communicate(timeout=30)
    elapsed = time.perf_counter() - t0
    assert proc.returncode == 130, err
    assert elapsed < 2.0, elapsed
    assert "Traceback" not in err and err.strip().count("\n") == 0 and "interrupted" in err
    time.sleep(0.5)
    assert not [k for k in kids if _running(k)]
    assert not (tmp_path / "d").exists()


def test_closed_stdout_pipe_is_quiet_not_an_internal_error():
    """``python -m toolbox scenarios --reference | head -0``: the reader goes away before the
    command writes; that is neither a bug (exit 1 with a traceback) nor bad input."""
    proc = subprocess.Popen([sys.executable, "-m", "toolbox", "scenarios", "--reference"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # the reader is gone before anything is written
    err = proc.stderr.read().decode()
    proc.wait(timeout=60)
    assert proc.returncode == 141, err
    assert "Traceback" not in err and "internal error" not in err
