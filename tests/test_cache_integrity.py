"""Issue 10, defects 2 and 3: every cached artifact is verified before use, rebuilt when the
check fails (never a crash, never a wrong number, never "bad input"), cache files are
readable by others, interrupted builds leave nothing behind, and keys come from content.

Each damaged-cache run happens in a child process with ``NHBOT_CACHE`` pointing to a copy
of a freshly built cache (a truncated library used to kill the loader with SIGBUS); its
numbers are compared bit for bit with a run on a fresh cache.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from toolbox.codegen import functions as F
from toolbox.codegen import keys
from toolbox.codegen.cache import FunctionCache, compiler_available
from toolbox.codegen.verified import MANIFEST_SUFFIX, Store, file_digest

REPO = Path(__file__).resolve().parents[1]
needs_gcc = pytest.mark.skipif(not compiler_available(), reason="needs gcc")

CHILD = r"""
import hashlib, json, sys
import numpy as np
from toolbox.sim.simulate import simulate
robust, engine = sys.argv[1], sys.argv[2]
res = simulate(scenario="circle", controller="nn", robust=robust, overrides={"T": 0.3}, engine=engine)
arrays = {n: np.ascontiguousarray(getattr(res, n)) for n in ("t", "q", "nu", "W", "tau", "vc")}
digest = hashlib.sha256(b"".join(a.tobytes() for a in arrays.values())).hexdigest()
print(json.dumps({"digest": digest, "cache": res.settings["timing"]["cache"],
                  "step": res.settings["step_function"], "key": res.settings["step_key"],
                  "q": arrays["q"].tolist(), "sympy": "sympy" in sys.modules}))
"""


def run_child(cache_dir: Path, robust: str = "sign", engine: str = "c") -> tuple[subprocess.CompletedProcess, dict]:
    env = {k: v for k, v in os.environ.items() if k != "NHBOT_NO_COMPILE"}
    env.update(PYTHONPATH=str(REPO), NHBOT_CACHE=str(cache_dir))
    proc = subprocess.run([sys.executable, "-c", CHILD, robust, engine], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)
    out = json.loads(proc.stdout.strip().splitlines()[-1]) if proc.returncode == 0 and proc.stdout.strip() else {}
    return proc, out


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """A cache built from nothing with the sign and the tanh runs, and their results."""
    if not compiler_available():
        pytest.skip("needs gcc")
    directory = tmp_path_factory.mktemp("fresh") / "cache"  # created by the cache itself
    runs = {}
    for robust in ("sign", "tanh"):
        proc, out = run_child(directory, robust)
        assert proc.returncode == 0, proc.stderr
        runs[robust] = out
    return directory, runs


def copy_of(fresh_dir: Path, tmp_path: Path) -> Path:
    target = tmp_path / "cache"
    shutil.copytree(fresh_dir, target)
    return target


def loop_library(directory: Path, step: str) -> Path:
    (lib,) = [p for p in directory.glob(f"{step}_loop_*.so")]
    return lib


def assert_rebuilt_and_right(directory: Path, expected: dict, robust: str = "sign") -> dict:
    proc, out = run_child(directory, robust)
    assert proc.returncode == 0, proc.stderr  # no crash, no usage error
    assert "invalid input" not in proc.stderr
    assert out["cache"]["rejected"] >= 1 and out["cache"]["compiled"] == 1, out["cache"]
    assert out["digest"] == expected["digest"]
    assert_array_equal(np.array(out["q"]), np.array(expected["q"]))
    # and the entry is sound again: the next process loads it as is
    proc, again = run_child(directory, robust)
    assert proc.returncode == 0, proc.stderr
    assert (again["cache"]["loaded"], again["cache"]["compiled"], again["cache"]["rejected"]) == (1, 0, 0)
    assert again["digest"] == expected["digest"] and again["sympy"] is False
    return out


# --------------------------------------------------------------------------- damaged loop libraries


@needs_gcc
def test_bit_flipped_loop_library_is_rebuilt(fresh, tmp_path):
    directory = copy_of(fresh[0], tmp_path)
    lib = loop_library(directory, fresh[1]["sign"]["step"])
    data = bytearray(lib.read_bytes())
    data[len(data) // 2] ^= 0x10
    lib.write_bytes(bytes(data))
    assert_rebuilt_and_right(directory, fresh[1]["sign"])


@needs_gcc
def test_truncated_loop_library_is_rebuilt_not_a_crash(fresh, tmp_path):
    directory = copy_of(fresh[0], tmp_path)
    lib = loop_library(directory, fresh[1]["sign"]["step"])
    data = lib.read_bytes()
    lib.write_bytes(data[: len(data) // 3])  # today: SIGBUS in dlopen
    assert_rebuilt_and_right(directory, fresh[1]["sign"])


@needs_gcc
def test_garbage_loop_library_is_rebuilt(fresh, tmp_path):
    directory = copy_of(fresh[0], tmp_path)
    lib = loop_library(directory, fresh[1]["sign"]["step"])
    lib.write_bytes(b"\x7fELF garbage " * 100)
    assert_rebuilt_and_right(directory, fresh[1]["sign"])


@needs_gcc
def test_tanh_library_under_the_sign_name_is_detected(fresh, tmp_path):
    directory = copy_of(fresh[0], tmp_path)
    assert fresh[1]["sign"]["digest"] != fresh[1]["tanh"]["digest"]
    sign = loop_library(directory, fresh[1]["sign"]["step"])
    tanh = loop_library(directory, fresh[1]["tanh"]["step"])
    shutil.copyfile(tanh, sign)
    # even with the tanh entry's manifest copied as well, the manifest names another entry
    shutil.copyfile(tanh.with_name(tanh.name[:-3] + MANIFEST_SUFFIX), sign.with_name(sign.name[:-3] + MANIFEST_SUFFIX))
    out = assert_rebuilt_and_right(directory, fresh[1]["sign"])
    assert out["digest"] != fresh[1]["tanh"]["digest"]


@needs_gcc
def test_garbage_in_step_function_and_model_info_is_rebuilt(fresh, tmp_path):
    directory = copy_of(fresh[0], tmp_path)
    step = fresh[1]["sign"]["step"]
    loop_library(directory, step).unlink()  # the loop must be rebuilt from the step entry
    for path in directory.glob(f"{step}_[0-9a-f]*.casadi"):
        path.write_bytes(b"not a casadi function")
    for path in directory.glob("paper_info_*.json"):
        path.write_text("{garbage")
    for path in directory.glob("model_paper_*.json"):
        if not path.name.endswith(MANIFEST_SUFFIX):
            path.write_text('{"model": "paper", "canonical_sha256": "0"}')
    proc, out = run_child(directory)
    assert proc.returncode == 0, proc.stderr
    assert out["cache"]["rejected"] >= 1 and out["cache"]["compiled"] == 1, out["cache"]
    assert out["digest"] == fresh[1]["sign"]["digest"]
    assert out["key"] == fresh[1]["sign"]["key"]  # the rebuilt name index gives the same key


# --------------------------------------------------------------------------- FunctionCache entries


def _builder(name="integrity_f", scale=2.0):
    def build():
        x = ca.SX.sym("x", 2)
        return ca.Function(name, [x], [scale * ca.sin(x)], ["x"], ["y"])
    return build


def _values(f, scale=2.0):
    got = np.asarray(f(x=[0.3, -1.1])["y"]).ravel()
    assert_array_equal(got, np.asarray(_builder(scale=scale)()(x=[0.3, -1.1])["y"]).ravel())


@needs_gcc
@pytest.mark.parametrize("damage", ["garbage_so", "truncated_so", "garbage_casadi", "no_manifest", "bad_manifest"])
def test_function_cache_rebuilds_a_damaged_entry(tmp_path, damage):
    cache = FunctionCache(tmp_path)
    _values(cache.get("integrity_f", "k1", _builder()))
    so, casadi_file = tmp_path / "integrity_f_k1.so", tmp_path / "integrity_f_k1.casadi"
    manifest = tmp_path / f"integrity_f_k1{MANIFEST_SUFFIX}"
    if damage == "garbage_so":
        tmp = tmp_path / "x"
        tmp.write_bytes(b"garbage" * 50)
        os.replace(tmp, so)  # a new file: the library loaded above stays mapped
    elif damage == "truncated_so":
        data = so.read_bytes()
        tmp = tmp_path / "x"
        tmp.write_bytes(data[:100])
        os.replace(tmp, so)
    elif damage == "garbage_casadi":
        so.unlink()
        casadi_file.write_bytes(b"garbage")
    elif damage == "no_manifest":
        manifest.unlink()
    else:
        manifest.write_text("[1, 2")
    again = FunctionCache(tmp_path)
    f = again.get("integrity_f", "k1", _builder())
    _values(f)
    assert again.stats["compiled"] == 1 and again.stats["rejected"] >= 1, again.stats
    path = Store(tmp_path).lookup("integrity_f_k1", ".so")
    assert path is not None
    if damage in ("garbage_so", "truncated_so", "no_manifest", "bad_manifest"):
        # the usual path was dlopen-ed in this process: the rebuild has a new name
        assert path.name.startswith("integrity_f_k1-") and path.name.endswith(".so")
    third = FunctionCache(tmp_path)
    _values(third.get("integrity_f", "k1", _builder()))
    assert third.stats["loaded"] == 1 and third.stats["compiled"] == 0 and third.stats["rejected"] == 0


def test_garbage_model_info_is_derived_again(tmp_path):
    cache = FunctionCache(tmp_path)
    info = F.model_info("paper", cache)
    (path,) = [p for p in tmp_path.glob("paper_info_*.json") if not p.name.endswith(MANIFEST_SUFFIX)]
    path.write_text('{"model": "paper", "coordinates": ["x"]')
    F._INFO_MEMO.clear()
    assert F.model_info("paper", FunctionCache(tmp_path)) == info
    assert json.loads(path.read_text())["coordinates"] == list(info.coordinates)


def test_manifest_records_digests_and_inputs(tmp_path):
    cache = FunctionCache(tmp_path)
    F.symbolic("paper", "wheels", cache)
    (m,) = tmp_path.glob(f"paper_wheels_*{MANIFEST_SUFFIX}")
    doc = json.loads(m.read_text())
    rec = doc["files"][".casadi"]
    assert rec["sha256"] == hashlib.sha256((tmp_path / rec["name"]).read_bytes()).hexdigest()
    inputs = doc["inputs"][".casadi"]
    assert inputs["purpose"] == "wheels" and inputs["model"] == "paper" and inputs["casadi"] == ca.__version__
    assert inputs["model_sha256"] == keys.model_digest("paper")


# --------------------------------------------------------------------------- permissions, temporaries


@needs_gcc
def test_cache_files_are_readable_by_others(fresh):
    directory = fresh[0]
    assert stat.S_IMODE(directory.stat().st_mode) == 0o755  # not tempfile's 0700
    files = [p for p in directory.iterdir()]
    assert files
    for p in files:
        mode = stat.S_IMODE(p.stat().st_mode)
        assert p.is_file(), p
        assert mode == (0o755 if p.suffix == ".so" else 0o644), (p.name, oct(mode))


def test_stale_temporaries_are_collected_when_the_cache_opens(tmp_path):
    """Only the toolbox's marked temporaries of processes that are gone are removed: a
    ``.tmp-*`` without the marker (a user's, another program's) stays, however old."""
    import json

    from toolbox.core.atomic import MARKER, make_temp_dir

    old = time.time() - 7200
    foreign_file = tmp_path / ".tmp-abc-x.so"
    foreign_file.write_bytes(b"partial")
    foreign_dir = tmp_path / ".tmp-loop-xyz"
    foreign_dir.mkdir()
    (foreign_dir / "nhbot_step.c").write_text("/* not ours */")
    for p in (foreign_file, foreign_dir):
        os.utime(p, (old, old))
    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout.strip())
    young_dead = make_temp_dir(tmp_path, f"{dead}-build")  # a fresh temporary of a process that is gone
    mark = json.loads((young_dead / MARKER).read_text())
    (young_dead / MARKER).write_text(json.dumps({**mark, "pid": dead, "start": None}))
    alive = make_temp_dir(tmp_path, "building")  # a running build (our parent is alive) is left alone
    mark = json.loads((alive / MARKER).read_text())
    (alive / MARKER).write_text(json.dumps({**mark, "pid": os.getppid(), "start": None}))
    code = f"""
        from toolbox.codegen.cache import FunctionCache
        import casadi as ca
        x = ca.SX.sym("x")
        FunctionCache({str(tmp_path)!r}).get("tmp_f", "k", lambda: ca.Function("tmp_f", [x], [2 * x]))
    """
    env = {**os.environ, "PYTHONPATH": str(REPO), "NHBOT_NO_COMPILE": "1"}
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted([alive.name, foreign_file.name, foreign_dir.name, "tmp_f_k.casadi",
                            f"tmp_f_k{MANIFEST_SUFFIX}"]), names


@needs_gcc
def test_an_interrupted_build_leaves_no_temporary(tmp_path):
    """A build killed while compiling leaves its build directory; the next process removes it."""
    code = f"""
        import os, casadi as ca
        from toolbox.codegen import cache as C
        real = C.subprocess.run
        def killed(*a, **k):
            os._exit(9)  # killed in the middle of gcc
        C.subprocess.run = killed
        x = ca.SX.sym("x")
        C.FunctionCache({str(tmp_path)!r}).get("int_f", "k", lambda: ca.Function("int_f", [x], [2 * x]))
    """
    env = {k: v for k, v in os.environ.items() if k != "NHBOT_NO_COMPILE"}
    env["PYTHONPATH"] = str(REPO)
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 9
    assert [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]  # the interrupted build's directory
    cache = FunctionCache(tmp_path)
    x = ca.SX.sym("x")
    f = cache.get("int_f", "k", lambda: ca.Function("int_f", [x], [2 * x]))
    assert float(f(1.5)) == 3.0
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


# --------------------------------------------------------------------------- keys from content


def changed_paper(factor=2):
    """The 'paper' model with another chassis inertia, under the same name."""
    import dataclasses

    from derivation import symbols as S
    from derivation.models import paper

    base = paper()
    (chassis,) = base.bodies
    return dataclasses.replace(base, bodies=(dataclasses.replace(chassis, inertia=factor * S.I - S.m * S.d**2),))


def test_same_name_changed_model_gets_another_key_and_other_numbers(tmp_path):
    cache = FunctionCache(tmp_path)
    original, changed = F._robot_model("paper"), changed_paper()
    assert changed.name == original.name == "paper"
    assert keys.canonical_form(changed) != keys.canonical_form(original)
    assert keys.model_digest(changed) != keys.model_digest("paper") == keys.model_digest(original)
    for purpose in ("plant", "nn", "info"):
        assert F.function_key(changed, purpose, cache) != F.function_key("paper", purpose, cache)
    assert keys.function_key(changed_paper(), "plant") == keys.function_key(changed, "plant")  # content, not identity
    x = dict(q=[0.1, 0.2, 0.3], nu=[0.4, -0.1], tau=[1.0, 2.0], params=[10, 5, 0, 0.5, 0.05], taud=[0.0, 0.0])
    a = F.symbolic("paper", "plant", cache)(**x)["nudot"]
    b = F.symbolic(changed, "plant", cache)(**x)["nudot"]
    a, b = np.asarray(a).ravel(), np.asarray(b).ravel()
    # d = 0: Mbar = diag(m, I) against diag(m, 2 I): the same forward, half the turning acceleration
    assert_allclose(b, [a[0], a[1] / 2], rtol=1e-14, atol=0)
    assert len(list(tmp_path.glob(f"paper_plant_*{MANIFEST_SUFFIX}"))) == 2


def test_one_key_scheme_for_every_generated_function(tmp_path, monkeypatch):
    """functions, the proof's Lyapunov functions, the linearisations and the step all key through
    codegen.keys.function_key: a changed canonical form of the model changes each of them."""
    from toolbox.analysis import lyapunov
    from toolbox.sim import steps
    from toolbox.sim.integrator import StepPlan

    monkeypatch.setenv("NHBOT_CACHE", str(tmp_path))
    cache = FunctionCache(tmp_path)
    before = {"nn": F.function_key("paper", "nn", cache), "lyapunov": lyapunov.function_key("paper", cache)}
    plan = next(iter(_some_plan()))
    before["step"] = steps.step_key(plan, cache)
    real = keys.model_digest
    monkeypatch.setattr(keys, "model_digest", lambda m, store=None: "0" * 64 if m == "paper" else real(m, store))
    assert F.function_key("paper", "nn", cache) != before["nn"]
    assert lyapunov.function_key("paper", cache) != before["lyapunov"]
    assert steps.step_key(plan, cache) != before["step"]
    assert isinstance(plan, StepPlan)


def _some_plan():
    from toolbox.sim import simulate as S

    prep = S._prepare("circle", "nn", **S._defaults(), overrides={"T": 0.1})
    yield prep.plan


def test_file_digest_sees_a_rewrite_with_the_same_size_and_mtime(tmp_path):
    p = tmp_path / "f.bin"
    p.write_bytes(b"a" * 64)
    first = file_digest(p)
    st = p.stat()
    time.sleep(0.05)  # file times tick with the kernel clock (a few ms)
    p.write_bytes(b"b" * 64)
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))  # same size, same mtime: ctime still moves
    assert file_digest(p) != first
