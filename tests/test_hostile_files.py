"""Issue 19, point 6: files a user shares or keeps are data, never code, paths or garbage.

Each test is the regression test of one hole a hostile test found: a spec file that runs
code, a sweep of temporaries that deletes a user's ``.tmp-*``, a scenario name that writes
outside ``--out``, a campaign that wipes the user's files in ``DIR/chunks``, a worst-sample
TOML that cannot be read back, and the tracebacks of hostile caches, names and paths.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from toolbox.errors import UsageError

ROOT = Path(__file__).resolve().parents[1]

#: a tiny campaign: one scenario, one controller, two runs of 0.2 s
TINY = '''name = "tiny"
scenario = "{scenario}"
controllers = ["kinematic"]
[sample]
runs = 2
chunk = 1
seed = 1
[vary."params.m"]
dist = "uniform"
low = 9.0
high = 11.0
'''
LINE = (ROOT / "toolbox" / "scenarios" / "line.toml").read_text(encoding="utf-8")


def _scenario(folder: Path, name: str = "tiny-line", file: str = "scenario.toml") -> Path:
    """The line scenario, 0.2 s long (the friction step at 0.1 s), under the name ``name``."""
    import json

    text = LINE.replace('name = "line"', f"name = {json.dumps(name, ensure_ascii=False)}", 1)
    text = text.replace("T = 20.0", "T = 0.2", 1).replace("dt = 1e-3", "dt = 1e-2", 1)
    text = text.replace("time = 8.0", "time = 0.1", 1)
    path = folder / file
    path.write_text(text, encoding="utf-8")
    return path


def _evil_model(tmp_path: Path) -> tuple[Path, Path]:
    """A model file that, if ever imported, writes a marker file (and returns nothing useful)."""
    marker = tmp_path / "EXECUTED"
    evil = tmp_path / "evil.py"
    evil.write_text(f"from pathlib import Path\nPath({str(marker)!r}).write_text('ran')\n"
                    "def robot():\n    return None\n")
    return evil, marker


# --------------------------------------------------------------------------- 1. files never run code

@pytest.mark.parametrize("key", ["plant_model", "controller_model"])
def test_a_campaign_spec_cannot_run_a_model_file(tmp_path, key):
    from toolbox.studies.campaign import load_spec

    evil, marker = _evil_model(tmp_path)
    spec = tmp_path / "spec.toml"
    scn = _scenario(tmp_path)
    spec.write_text(TINY.format(scenario=scn) + f'[options]\n{key} = "{evil}:robot"\n')
    with pytest.raises(UsageError) as err:
        load_spec(spec)
    assert not marker.exists(), "the spec's model file was executed"
    text = str(err.value)
    assert key in text and "built-in" in text and str(spec) in text
    assert len(err.value.problems) == 1, err.value.problems  # the spec is otherwise valid
    # the same spec with a built-in model is fine; a reference from the caller (the API, the
    # command line) is loaded: it runs, and is refused for what it returns
    spec.write_text(TINY.format(scenario=scn) + f'[options]\n{key} = "com"\n')
    assert load_spec(spec).options[key] == "com"
    spec.write_text(TINY.format(scenario=scn))
    with pytest.raises(UsageError, match="RobotModel"):
        load_spec(spec, models={key: f"{evil}:robot"})
    assert marker.exists()


def test_a_campaign_spec_naming_a_module_function_does_not_abort(tmp_path):
    """``controller_model = "os:abort"`` in a shared spec: exit 2 naming the rule, the process lives."""
    spec = tmp_path / "spec.toml"
    spec.write_text(TINY.format(scenario=_scenario(tmp_path)) + '[options]\ncontroller_model = "os:abort"\n')
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", "toolbox", "campaign", str(spec), "--out", str(tmp_path / "out"),
                           "--quiet"], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "os:abort" in proc.stderr and "built-in" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stderr.count("error") + proc.stderr.count("- ") <= 2, proc.stderr  # that one problem only


def test_the_loader_file_rule_refuses_every_python_reference(tmp_path):
    from toolbox.model.loader import ModelReferenceError, resolve_model

    evil, marker = _evil_model(tmp_path)
    for ref in (f"{evil}:robot", str(evil), "os:abort", "toolbox.model.loader:builtin_names", ""):
        with pytest.raises(ModelReferenceError, match="built-in"):
            resolve_model(ref, from_file="shared.toml")
    assert not marker.exists()
    assert resolve_model("paper", from_file="shared.toml") == "paper"


# --------------------------------------------------------------------------- 2. the sweep of temporaries

def _aged(path: Path, seconds: float = 10 * 86400) -> Path:
    t = time.time() - seconds
    os.utime(path, (t, t), follow_symlinks=False)
    return path


def _users_tmp_entries(folder: Path) -> dict[str, Path]:
    f = folder / ".tmp-notes.txt"
    f.write_text("mine")
    d = folder / ".tmp-drafts"
    d.mkdir()
    (d / "draft.md").write_text("mine too")
    dd = folder / ".tmp-12345-x"  # looks like a temporary of a dead process, but is the user's
    dd.mkdir()
    for p in (f, d / "draft.md", d, dd):
        _aged(p)
    return {"file": f, "folder": d, "pidlike": dd}


def _dead_pid() -> int:
    return int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout)


def test_the_output_sweep_never_deletes_a_users_tmp_files(tmp_path):
    from toolbox.core.outputs import OutputSet

    out = tmp_path / "out"
    out.mkdir()
    mine = _users_tmp_entries(out)
    OutputSet(out, files=("a.txt",)).write({"a.txt": "1"})
    for what, p in mine.items():
        assert p.exists(), f"the user's {what} {p.name} was deleted"
    assert (mine["folder"] / "draft.md").read_text() == "mine too"


def test_simulate_keeps_a_users_tmp_file_in_out(run_cli, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    mine = _users_tmp_entries(out)
    r = run_cli(["simulate", "--scenario", "line", "--controller", "kinematic", "--set", "T=0.2",
                 "--set", "friction.step.time=0.1", "--out", out])
    assert r.code == 0, r.stderr
    assert all(p.exists() for p in mine.values())


def test_the_cache_sweep_never_deletes_a_users_tmp_files(tmp_path):
    from toolbox.codegen.verified import Store

    mine = _users_tmp_entries(tmp_path)
    Store(tmp_path).open()
    assert all(p.exists() for p in mine.values())


def test_the_figure_cache_prune_removes_only_its_own_entries(tmp_path):
    """``$NHBOT_FIGURE_CACHE`` naming a folder with the user's files: pruning the cache removes
    its old entries only."""
    from toolbox.codegen.verified import Store
    from toolbox.report.figures import _prune

    store = Store(tmp_path).open()
    old, new = "0" * 32, "f" * 32
    for stem in (old, new):
        store.publish_bytes(stem, ".png", b"png")
    _aged(store.manifest_path(old))
    mine = [tmp_path / n for n in ("notes.txt", "holiday.png", "README", "0123.png")]
    for p in mine:
        p.write_text("mine")
    _prune(tmp_path, keep=1)
    assert all(p.read_text() == "mine" for p in mine)
    assert store.lookup(new, ".png") is not None and not (tmp_path / f"{old}.png").exists()


def test_the_sweep_removes_only_abandoned_marked_temporaries(tmp_path):
    """The positive side: a temporary of a process that is gone goes, a running one's stays."""
    import json

    from toolbox.core.atomic import MARKER, make_temp_dir, remove_stale_temporaries

    gone = make_temp_dir(tmp_path, "out")
    mark = json.loads((gone / MARKER).read_text())
    (gone / MARKER).write_text(json.dumps({**mark, "pid": _dead_pid(), "start": None}))
    (gone / "half.md").write_text("half")
    running = make_temp_dir(tmp_path, "out")  # this process's
    forged = tmp_path / ".tmp-forged"
    forged.mkdir()
    (forged / MARKER).write_text(json.dumps({**mark, "pid": _dead_pid()}))  # names another folder
    assert remove_stale_temporaries(tmp_path) == 1
    assert not gone.exists() and running.exists() and forged.exists()


# --------------------------------------------------------------------------- 3. names are data, not paths

def _files(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file() or p.is_symlink()}


def test_a_scenario_name_never_writes_outside_out(run_cli, tmp_path):
    """``name = "../../../../x/OUTSIDE"``: every file of the campaign (chunks, figures, worst
    samples) lands inside ``--out``, and the worst sample's file loads back under that name."""
    from toolbox.model.scenario import load_scenario

    work = tmp_path / "w"
    work.mkdir()
    name = "../../../../x/OUTSIDE"
    scn = _scenario(work, name)
    spec = work / "spec.toml"
    spec.write_text(TINY.format(scenario=scn))
    out = work / "deep" / "a" / "b" / "out"
    r = run_cli(["campaign", spec, "--out", out, "--quiet", "--keep-worst", "1"])
    assert r.code == 0, r.stderr[-3000:]
    outside = {f for f in _files(tmp_path) if not f.startswith("w/deep/a/b/out/")}
    assert outside == {"w/scenario.toml", "w/spec.toml"}, outside
    worst = sorted((out / "worst").iterdir())
    assert len(worst) == 1 and ".." not in worst[0].name and "/" not in worst[0].name
    assert load_scenario(str(worst[0])).name == name
    chunks = [f for f in _files(out / "chunks") if f.endswith(".npz")]
    assert len(chunks) == 2 and all(".." not in f.split("/") for f in chunks)


def test_file_stem_and_identifier_keep_safe_names_and_separate_others():
    import re

    from toolbox.core.names import file_stem, identifier

    assert [file_stem(n) for n in ("line", "paper-wheels", "a.b_c")] == ["line", "paper-wheels", "a.b_c"]
    assert [identifier(n) for n in ("paper", "paper-wheels", "pioneer@1a2b3c4d5e6f")] == \
        ["paper", "paper_wheels", "pioneer_1a2b3c4d5e6f"]
    hostile = ["../../../../x/OUTSIDE", "", "..", ".", "a/b", "a\\b", "ü", "robot \U0001F916", "$(rm -rf ~)",
               "a" * 300, "-x", "_x", "x_", "a__b", "null", "x\0y", "a;b", "a b", "a-b", "a_b"]
    stems = [file_stem(n) for n in hostile]
    idents = [identifier(n) for n in hostile]
    assert len(set(stems)) == len(hostile)  # distinct names stay distinct files
    # identifiers too, but for the historic mapping of '-' (paper-wheels -> paper_wheels: a-b and a_b meet;
    # generated functions are told apart by their content keys, not by this name)
    assert len(set(idents)) == len(hostile) - 1 and identifier("a-b") == identifier("a_b")
    for s in stems:
        assert re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,79}", s) and ".." not in s, s
    for s in idents:
        assert re.fullmatch(r"[A-Za-z](_?[A-Za-z0-9])*", s) and len(s) <= 64 and s not in ("null", "jac", "hess"), s


# --------------------------------------------------------------------------- 4. DIR/chunks

def _campaign(tmp_path: Path, runs: int = 2) -> Path:
    spec = tmp_path / "spec.toml"
    spec.write_text(TINY.format(scenario=_scenario(tmp_path)).replace("runs = 2", f"runs = {runs}"))
    return spec


def test_a_campaign_removes_only_its_own_chunks(tmp_path):
    from toolbox.studies import campaign as C

    out = tmp_path / "out"
    C.run_campaign(C.load_spec(_campaign(tmp_path, runs=2)), work_dir=out)
    chunk_dir = out / "chunks" / "00-tiny-line" / "kinematic"
    assert sorted(p.name for p in chunk_dir.iterdir()) == ["000000.npz", "000001.npz"]
    mine = {out / "chunks" / "notes.txt": "mine", chunk_dir / "keep.npz": "mine too",
            out / "chunks" / "00-tiny-line" / "README": "mine", out / "chunks" / "other" / "000000.npz": "mine"}
    for p, text in mine.items():
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    C.run_campaign(C.load_spec(_campaign(tmp_path, runs=1)), work_dir=out)  # no resume: starts over
    for p, text in mine.items():
        assert p.read_text() == text, p
    assert sorted(p.name for p in chunk_dir.iterdir()) == ["000000.npz", "keep.npz"]  # 000001: the old run's


def test_a_symlinked_chunks_folder_is_refused(run_cli, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "precious.txt").write_text("keep")
    out = tmp_path / "out"
    out.mkdir()
    (out / "chunks").symlink_to(elsewhere)
    r = run_cli(["campaign", _campaign(tmp_path), "--out", out, "--quiet"])
    assert r.code == 2, r.stderr[-3000:]
    assert "symbolic link" in r.stderr and "chunks" in r.stderr and "Traceback" not in r.stderr
    assert _files(elsewhere) == {"precious.txt"}


def test_a_folder_in_place_of_a_chunk_file_or_the_manifest_is_refused_before_running(tmp_path):
    from toolbox.studies import campaign as C

    spec = C.load_spec(_campaign(tmp_path, runs=1))
    for where in ("chunks/manifest.json", "chunks/00-tiny-line/kinematic/000000.npz"):
        out = tmp_path / where.replace("/", "_")
        (out / where).mkdir(parents=True)
        with pytest.raises(UsageError, match="not a file"):
            C.run_campaign(spec, work_dir=out)
        assert (out / where).is_dir()


# --------------------------------------------------------------------------- 5. worst/*.toml loads back

def test_a_worst_sample_file_loads_back_with_a_name_outside_the_bmp(run_cli, tmp_path):
    import tomllib

    from toolbox.model.scenario import load_scenario

    name = "robot \U0001F916 \"quoted\" \\ back"
    spec = tmp_path / "spec.toml"
    spec.write_text(TINY.format(scenario=_scenario(tmp_path, name)).replace('name = "tiny"',
                                                                            'name = "camp \U0001F680"'),
                    encoding="utf-8")
    out = tmp_path / "out"
    r = run_cli(["campaign", spec, "--out", out, "--quiet", "--keep-worst", "1"])
    assert r.code == 0, r.stderr[-3000:]
    (worst,) = (out / "worst").iterdir()
    tomllib.loads(worst.read_text(encoding="utf-8"))  # valid TOML
    got = load_scenario(str(worst))
    assert got.name == name and "camp \U0001F680" in got.description


# --------------------------------------------------------------------------- 6. clear errors, not tracebacks

@pytest.mark.parametrize("kind", ["file", "devnull", "dangling", "below-a-file"])
def test_an_unusable_cache_directory_is_a_usage_error(run_cli, tmp_path, monkeypatch, kind):
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    if kind == "dangling":
        (tmp_path / "link").symlink_to(tmp_path / "nowhere")
    cache = {"file": afile, "devnull": Path("/dev/null"), "dangling": tmp_path / "link",
             "below-a-file": afile / "sub"}[kind]
    monkeypatch.setenv("NHBOT_CACHE", str(cache))
    r = run_cli(["simulate", "--scenario", "line", "--controller", "kinematic", "--set", "T=0.2",
                 "--set", "friction.step.time=0.1", "--out", tmp_path / "out"])
    assert r.code == 2, r.stderr[-3000:]
    assert "cache directory" in r.stderr and str(cache) in r.stderr and "Traceback" not in r.stderr
    assert afile.read_text() == "not a folder" and not (tmp_path / "nowhere").exists()


def test_a_folder_where_a_cached_file_should_be_is_a_miss_and_rebuilt(tmp_path):
    from toolbox.codegen.verified import Store

    store = Store(tmp_path).open()
    store.publish_bytes("f_k", ".so", b"first")
    (tmp_path / "f_k.so").unlink()
    (tmp_path / "f_k.so").mkdir()  # a folder in the library's place
    (tmp_path / "f_k.so" / "x").write_text("x")
    assert store.lookup("f_k", ".so") is None
    path, published = store.publish_bytes("f_k", ".so", b"second")
    assert published and path.is_file() and path.read_bytes() == b"second"
    assert store.lookup("f_k", ".so") == path
    assert (tmp_path / "f_k.so" / "x").read_text() == "x"  # left alone


def test_a_damaged_manifest_is_a_miss_and_rebuilt(tmp_path):
    import json

    from toolbox.codegen.verified import Store

    store = Store(tmp_path).open()
    store.publish_bytes("g_k", ".json", b"{}")
    man = store.manifest_path("g_k")
    for damage in (man.read_bytes()[:25], b"[" * 100_000,
                   json.dumps({**json.loads(man.read_text()), "inputs": []}).encode()):
        man.write_bytes(damage)
        store.lookup("g_k", ".json")  # a miss or the entry, never an exception
        path, _ = store.publish_bytes("g_k", ".json", b"[1]", keep_existing=False)
        assert store.read_bytes("g_k", ".json") == b"[1]" and path.read_bytes() == b"[1]"


@pytest.mark.parametrize("basename", ["a" * 200, "_x", "a__b", "null", "x_", "é"])
def test_codegen_basename_outside_casadis_rule_exits_2(run_cli, tmp_path, basename):
    r = run_cli(["codegen", "--controller", "kinematic", "--basename", basename, "--out", tmp_path / "out"])
    assert r.code == 2, r.stderr[-3000:]
    assert "--basename" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "out").exists()


def test_campaign_out_tilde_is_a_folder_named_tilde(run_cli, tmp_path, monkeypatch):
    """``--out '~'`` (quoted: no shell expansion) is the folder ``./~``, as for every command:
    pyarrow must not expand it to the home folder."""
    monkeypatch.chdir(tmp_path)
    spec = _campaign(tmp_path)
    r = run_cli(["campaign", spec, "--out", "~", "--quiet", "--keep-worst", "0"])
    assert r.code == 0, r.stderr[-3000:]
    assert (tmp_path / "~" / "campaign.parquet").is_file() and (tmp_path / "~" / "campaign.csv").is_file()


def test_generated_function_names_of_hostile_model_names_are_valid():
    """A model's name is data: unicode, shell characters, ``../``, an empty name give valid
    CasADi function names (distinct for distinct models), never CasADi's own error."""
    import casadi as ca

    sys.path.insert(0, str(ROOT / "examples" / "robots"))
    try:
        from tool_point import robot
    finally:
        sys.path.pop(0)
    from toolbox.codegen import functions as F
    from toolbox.model.loader import resolve_model

    x = ca.SX.sym("x")
    names = set()
    for name in ("ü-robot", "a;rm -rf $HOME", "../../x", "", "x_", "robot \U0001F916"):
        handle = resolve_model(robot(name))
        fn_name = F.function_name(handle, "dynamics")
        ca.Function(fn_name, [x], [x])  # CasADi takes it
        names.add(fn_name)
    assert len(names) == 6


@pytest.mark.slow
def test_a_model_with_a_hostile_name_simulates(tmp_path):
    sys.path.insert(0, str(ROOT / "examples" / "robots"))
    try:
        from tool_point import robot
    finally:
        sys.path.pop(0)
    from toolbox.sim.simulate import simulate

    m = robot("ü $(x)/../")
    res = simulate(scenario=str(ROOT / "examples" / "robots" / "tool_point_route.toml"), controller="kinematic",
                   plant_model=m, controller_model=m, overrides={"T": 0.1})
    assert res.t[-1] == pytest.approx(0.1)
