"""The README's snippets run from any directory (issue 19, point 5), and every path a user gives is
relative to the current working directory, never to the checkout.

The snippets are README.md's own fenced blocks, found by what they contain: the ```python blocks
("From Python", the step-wise controller, "Your own robot") and the first ```sh block of "Your own
robot" (the second one, bench/fmu/linearize/campaign of the tool-point robot, is not run here: minutes).
Each runs in a fresh interpreter whose working directory is an empty temporary folder; the
checkout under test is put on ``PYTHONPATH`` (what the venv's ``.pth`` does after ``make``)."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

#: a README block, named by a string only it contains
BLOCKS = {"from_python.py": ("python", 'plant_model="com"'), "stepwise.py": ("python", "make_controller("),
          "your_own_robot.py": ("python", "examples_dir()"), "your_own_robot.sh": ("sh", "--template line --model")}


def readme_block(name: str) -> str:
    """The text of the README's fenced block ``name`` (:data:`BLOCKS`); exactly one block must match."""
    import re

    lang, marker = BLOCKS[name]
    found = [m.group(1) for m in re.finditer(rf"^```{lang}\n(.*?)^```$", README.read_text(), re.S | re.M)
             if marker in m.group(1)]
    assert len(found) == 1, f"README.md: {len(found)} ```{lang} blocks contain {marker!r}"
    return found[0]

#: the sh lines run here: cheap, with a short horizon where a run is simulated (the line template's
#: friction step at 8 s is after T = 0.5 s: the override removes it). The others (derivation, verify,
#: study: minutes; the `...` placeholder) are not run; linearize is in the slow tier.
QUICK_SH = {"python -m toolbox scenarios": "", "python -m toolbox simulate  --scenario": " --set T=0.5 --set friction=null",
            "python -m toolbox codegen": ""}
SLOW_SH = {"python -m toolbox linearize": ""}


def _env(tmp_path: Path) -> dict[str, str]:
    """The test's environment with a ``python`` on PATH that is this interpreter (the venv's, as after
    ``make``) and the checkout under test importable."""
    bin_dir = tmp_path / ".bin"
    bin_dir.mkdir(exist_ok=True)
    shim = bin_dir / "python"  # a script, not a symlink: the venv is found from the executable's own path
    if not shim.exists():
        shim.write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
        shim.chmod(0o755)
    env = dict(os.environ)
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return env


def _run(cmd, cwd: Path, env: dict, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("name", ["from_python.py", "stepwise.py",
                                  pytest.param("your_own_robot.py", marks=pytest.mark.slow)])  # derives a model
def test_python_snippets_run_from_any_directory(name, tmp_path):
    work = tmp_path / "somewhere"
    work.mkdir()
    script = tmp_path / name
    script.write_text(readme_block(name))
    proc = _run([sys.executable, script], work, _env(tmp_path))
    assert proc.returncode == 0, proc.stderr
    if name == "stepwise.py":
        assert proc.stdout.startswith("position error ")
    else:
        success, iae = proc.stdout.split()
        assert success == "True" and 0 < float(iae) < 10
    assert sorted(p.name for p in work.iterdir()) == []  # a snippet writes nothing where it runs


def _sh_script(selection: dict[str, str]) -> str:
    lines = readme_block("your_own_robot.sh").splitlines()
    out = ["set -eu", lines[0]]  # EX=...: the examples' folder
    for line in lines[1:]:
        command = line.split("  #")[0].split(" # ")[0].rstrip()
        for prefix, extra in selection.items():
            if command.startswith(prefix) and "..." not in command:
                head, redirect, target = command.partition(" > ")
                out.append(head + extra + (f" > {target}" if redirect else ""))
    return "\n".join(out) + "\n"


@pytest.mark.slow
def test_sh_snippet_runs_from_any_directory(tmp_path):
    work = tmp_path / "somewhere"
    work.mkdir()
    script = _sh_script(QUICK_SH)
    assert script.count("python -m toolbox") == 3
    proc = _run(["bash", "-c", script], work, _env(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert (work / "my.toml").is_file() and (work / "c" / "README.txt").is_file()  # outputs where the user is
    assert '"iae_position"' in proc.stdout


@pytest.mark.slow
def test_sh_snippet_linearize_line(tmp_path):
    """The README's linearize line for pioneer on the template written for it (12 weights; an equal
    Gamma broadcasts, toolbox.core.broadcast.per_weight)."""
    work = tmp_path / "somewhere"
    work.mkdir()
    script = _sh_script({"python -m toolbox scenarios": "", **SLOW_SH}).replace(
        "--scenario my.toml", "--scenario my.toml --out lin")
    proc = _run(["bash", "-c", script], work, _env(tmp_path), timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert (work / "lin" / "linearization.json").is_file()


@pytest.mark.slow
def test_user_paths_are_relative_to_the_working_directory(tmp_path):
    """A model file and a scenario file of the user's, named relative to where the user is: found
    there (not in the checkout); from another directory, one message naming each path and the
    directory it was looked for in (exit 2, no traceback)."""
    mine = tmp_path / "project" / "mine"
    mine.mkdir(parents=True)
    shutil.copy(ROOT / "examples" / "robots" / "tool_point.py", mine / "my_robot.py")
    shutil.copy(ROOT / "examples" / "robots" / "tool_point_route.toml", mine / "route.toml")
    argv = [sys.executable, "-m", "toolbox", "simulate", "--scenario", "mine/route.toml", "--controller", "nn",
            "--model", "mine/my_robot.py:robot", "--set", "T=0.5", "--out", "out"]
    env = _env(tmp_path)
    ok = _run(argv, tmp_path / "project", env)
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "project" / "out" / "metrics.json").is_file()

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    bad = _run(argv, elsewhere, env)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr, bad.stderr
    for name in ("mine/route.toml", "mine/my_robot.py"):
        line = next(x for x in bad.stderr.splitlines() if name in x)
        assert str(elsewhere) in line, bad.stderr
    assert not (elsewhere / "out").exists()


def test_python_api_names_the_path_and_the_directory(tmp_path, monkeypatch):
    from toolbox import UsageError, load_scenario, resolve_model

    monkeypatch.chdir(tmp_path)
    with pytest.raises(UsageError) as exc:
        load_scenario("examples/robots/tool_point_route.toml")
    assert "'examples/robots/tool_point_route.toml'" in str(exc.value) and str(tmp_path) in str(exc.value)
    with pytest.raises(UsageError) as exc:
        resolve_model("examples/robots/tool_point.py:robot")
    assert "'examples/robots/tool_point.py'" in str(exc.value) and str(tmp_path) in str(exc.value)


def test_examples_dir_is_the_checkouts_examples():
    import toolbox

    path = toolbox.examples_dir()
    assert path.is_absolute() and path == ROOT / "examples"
    assert (path / "robots" / "pioneer.py").is_file() and (path / "robots" / "tool_point_route.toml").is_file()
