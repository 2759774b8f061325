"""The same answer on every machine (issue 19, point 1).

* ``toolbox.core.portable`` gives the C library's value element by element, whatever NumPy's SIMD
  dispatch (checked against a plain-Python loop, and in a subprocess with NumPy's other dispatch path
  forced through ``NPY_DISABLE_CPU_FEATURES``).
* The references (the only transcendental NumPy code that feeds a simulation) and a short simulation
  give the same bits with either dispatch path.
* ``toolbox.core.equivalence`` rules, and the one output writer keeping an equivalent file.
* The LQR design's extreme-value verdict depends on the design point only.
"""
from __future__ import annotations

import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from toolbox.core import equivalence, portable
from toolbox.core.outputs import OutputSet

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- portable math
@pytest.mark.parametrize("name, fn", [("sin", math.sin), ("cos", math.cos), ("tan", math.tan),
                                      ("tanh", math.tanh), ("exp", math.exp)])
def test_portable_unary_is_the_c_library_elementwise(name, fn):
    x = np.random.default_rng(3).uniform(-30, 30, (7, 11))
    got = getattr(portable, name)(x)
    expected = np.array([[fn(v) for v in row] for row in x.tolist()])
    assert got.shape == x.shape and got.dtype == np.float64
    assert np.array_equal(got, expected)


def test_portable_binary_broadcasts_and_matches_math():
    y = np.random.default_rng(4).uniform(-5, 5, (5, 1))
    x = np.random.default_rng(5).uniform(-5, 5, (1, 6))
    got = portable.arctan2(y, x)
    assert got.shape == (5, 6)
    assert np.array_equal(got, [[math.atan2(a, b) for b in x[0]] for a in y[:, 0]])
    assert np.array_equal(portable.hypot(y, x), [[math.hypot(a, b) for b in x[0]] for a in y[:, 0]])


def test_portable_special_values_follow_numpy_conventions():
    assert portable.exp(1e6) == math.inf
    assert portable.log(0.0) == -math.inf and math.isnan(portable.log(-1.0))
    assert math.isnan(portable.sin(math.inf)) and math.isnan(portable.cos(math.nan))
    assert portable.sin(0.5).shape == ()


def _other_dispatch_env() -> dict[str, str] | None:
    """The environment that makes NumPy take another SIMD path than the default on this machine:
    disable the best feature group found (X86_V4 on an AVX-512 machine, X86_V3 on an AVX2 one)."""
    from numpy._core._multiarray_umath import __cpu_features__ as features  # type: ignore[attr-defined]

    if os.environ.get("NPY_DISABLE_CPU_FEATURES"):  # this run is the forced path: the other one is the default
        return {k: v for k, v in os.environ.items() if k != "NPY_DISABLE_CPU_FEATURES"}
    for group in ("X86_V4", "X86_V3"):
        if features.get(group):
            return {**os.environ, "NPY_DISABLE_CPU_FEATURES": group}
    return None


# every NumPy transcendental ufunc moved one ULP up (what another CPU's vector kernels look like)
_PERTURB = r"""
class _Moved:
    def __init__(self, f):
        self.f = f

    def __call__(self, *a, **k):
        r = self.f(*a, **k)
        if isinstance(r, (np.ndarray, np.floating)) and r.dtype == np.float64:
            return np.nextafter(r, np.inf, out=r) if "out" in k else np.nextafter(r, np.inf)
        return r

    def __getattr__(self, name):
        return getattr(self.f, name)


for _name in ("sin", "cos", "tan", "tanh", "exp", "log", "arctan2", "arctan", "hypot", "power"):
    setattr(np, _name, _Moved(getattr(np, _name)))
"""

_PROBE = "PERTURB = " + repr(_PERTURB) + r"""
import hashlib, json, sys
import numpy as np
if "perturb" in sys.argv:  # a CPU whose vector libm rounds differently: every result one ULP up
    exec(PERTURB)
from toolbox.core import portable
from toolbox.model.scenario import load_scenario
x = np.linspace(-40.0, 40.0, 40001)
out = {f: hashlib.sha256(getattr(portable, f)(x).tobytes()).hexdigest() for f in ("sin", "cos", "tanh", "exp")}
out["np.tanh"] = hashlib.sha256(np.tanh(x).tobytes()).hexdigest()
t = np.linspace(0.0, 20.0, 20001)
for name in ("line", "circle", "ellipse"):
    out[name] = hashlib.sha256(np.ascontiguousarray(load_scenario(name).reference.sample(t)).tobytes()).hexdigest()
if "sim" in sys.argv:
    from toolbox import simulate, compute_metrics
    res = simulate(scenario="ellipse", controller="nn", overrides={"T": 16.0})
    out["sim"] = hashlib.sha256(np.ascontiguousarray(res.q).tobytes() + np.ascontiguousarray(res.tau).tobytes()).hexdigest()
    out["iae"] = repr(compute_metrics(res, backend="numpy")["iae_position"])
print(json.dumps(out))
"""


def _probe(env, *args):
    proc = subprocess.run([sys.executable, "-c", _PROBE, *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_references_and_a_simulation_do_not_depend_on_numpys_dispatch():
    env = _other_dispatch_env()
    assert env is not None, "no x86-64 v3/v4 feature group found: this test needs an x86-64 machine"
    here, other = _probe(dict(os.environ), "sim"), _probe(env, "sim")
    # the probe itself can see the two paths differ (np.tanh does on AVX2 machines), so the test
    # is able to fail; the toolbox's own values must not move
    portable_keys = [k for k in here if k != "np.tanh"]
    assert {k: here[k] for k in portable_keys} == {k: other[k] for k in portable_keys}


def test_references_do_not_depend_on_numpys_rounding():
    """SVML-style kernels (AVX-512) and the C library (AVX2) differ by an ULP here and there: with every
    NumPy transcendental ufunc moved one ULP, the references the simulations integrate keep their bits."""
    here, moved = _probe(dict(os.environ)), _probe(dict(os.environ), "perturb")
    assert here["np.tanh"] != moved["np.tanh"]  # the perturbation is in effect
    assert {k: here[k] for k in ("line", "circle", "ellipse")} == {k: moved[k] for k in ("line", "circle", "ellipse")}


# ----------------------------------------------------------------------------- equivalence rules
def _j(obj) -> bytes:
    return json.dumps(obj, indent=1).encode()


def test_json_floats_within_rtol_are_equivalent_and_beyond_are_not():
    a = {"x": 0.015291384319240448, "n": 3, "s": "ok", "l": [1.0, None, True]}
    close = dict(a, x=a["x"] * (1 + 1e-12))
    far = dict(a, x=a["x"] * (1 + 1e-7))
    assert equivalent_json(a, close)
    assert not equivalent_json(a, far)
    assert not equivalent_json(a, dict(a, n=4))            # integers exact
    assert not equivalent_json(a, dict(a, n=3.0))          # an int is not a float
    assert not equivalent_json(a, dict(a, s="ko"))
    assert not equivalent_json(a, {k: a[k] for k in reversed(list(a))})  # key order is part of the file
    assert not equivalent_json(a, dict(a, l=[1.0, None]))
    # a matrix: an entry that is zero up to rounding is compared at the matrix's scale ...
    K = {"K": [[2.0, -2.4e-16], [1e-31, 8.0]]}
    assert equivalent_json(K, {"K": [[2.0, 7.9e-17], [-2.4e-16, 8.0]]})
    assert not equivalent_json(K, {"K": [[2.0, 1e-6], [1e-31, 8.0]]})
    # ... but records in a list are not an array: each run's small metric keeps its own scale
    runs = {"runs": [{"e": 1e-5}, {"e": 100.0}]}
    assert not equivalent_json(runs, {"runs": [{"e": 1.1e-5}, {"e": 100.0}]})


def equivalent_json(a, b) -> bool:
    return equivalence.equivalent("x.json", _j(a), _j(b))


def test_a_layout_change_is_never_equivalent():
    doc = {"x": 0.5, "y": [1.0, 2.0]}
    one = json.dumps(doc, indent=1).encode()
    assert not equivalence.equivalent("x.json", one, one + b"\n")           # a trailing newline
    assert not equivalence.equivalent("x.json", one, json.dumps(doc, indent=2).encode())
    assert not equivalence.equivalent("m.csv", b"a,b\n1.0,2\n", b"a,b\r\n1.0,2\r\n")


def test_numbers_close_definition():
    assert equivalence.numbers_close(1.0, 1.0 + 5e-9)
    assert not equivalence.numbers_close(1.0, 1.0 + 2e-8)
    assert equivalence.numbers_close(1e-16, -2e-16, scale=2.0)   # at the scale of its array
    assert not equivalence.numbers_close(1e-16, -2e-16)
    assert not equivalence.numbers_close(0.0, 1e-300)      # relative: no absolute floor
    assert equivalence.numbers_close(math.nan, math.nan)
    assert not equivalence.numbers_close(math.inf, -math.inf)


def test_csv_cells():
    old = b"name,iae\nnn,0.1234567890123\nkinematic,2\n"
    assert equivalence.equivalent("m.csv", old, b"name,iae\nnn,0.1234567890124\nkinematic,2\n")
    assert not equivalence.equivalent("m.csv", old, b"name,iae\nnn,0.1235\nkinematic,2\n")
    assert not equivalence.equivalent("m.csv", old, b"name,iae\nnn,0.1234567890123\nkinematik,2\n")


@pytest.mark.parametrize("old, new, same", [
    ("IAE 0.1234 m", "IAE 0.1235 m", True),      # a rounding flip of the last printed digit
    ("IAE 0.1234 m", "IAE 0.1236 m", False),
    ("IAE 5.2e-07", "IAE 5.3e-07", True),
    ("IAE 5.2e-07", "IAE 5.2e-06", False),
    ("4 runs diverged", "5 runs diverged", False),  # integers are counts: exact
    ("1,200 N m", "1,201 N m", False),
    ("nn wins", "nmpc wins", False),
    ("a 0.5 b", "a 0.5 b 0.5", False),
])
def test_text_numbers(old, new, same):
    assert equivalence.equivalent("r.md", old.encode(), new.encode()) is same


def _png(y_shift=0.0, label="L"):
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from toolbox.report.figures import png_metadata

    fig = Figure(figsize=(4, 3))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    t = np.linspace(0, 10, 400)
    ax.plot(t, np.exp(-t / 3) * (1 + y_shift) + 0.01 * np.sin(7 * t))
    ax.set_ylabel(label)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, metadata=png_metadata(fig))
    return buf.getvalue()


def test_png_rule_absorbs_last_bits_but_not_a_visible_change_or_a_label():
    base = _png()
    assert equivalence.equivalent("f.png", base, _png(y_shift=3e-15))
    assert not equivalence.equivalent("f.png", base, _png(y_shift=0.05))
    assert not equivalence.equivalent("f.png", base, _png(label="L(t)"))


def test_html_embedded_images_are_compared_as_images():
    import base64
    page = "<p>IAE {n}</p><img src=\"data:image/png;base64,{img}\">"
    a = page.format(n="0.25", img=base64.b64encode(_png()).decode())
    b = page.format(n="0.25", img=base64.b64encode(_png(y_shift=3e-15)).decode())
    c = page.format(n="0.25", img=base64.b64encode(_png(y_shift=0.05)).decode())
    assert equivalence.equivalent("r.html", a.encode(), b.encode())
    assert not equivalence.equivalent("r.html", a.encode(), c.encode())


def test_unknown_kinds_and_garbage_are_never_equivalent():
    assert not equivalence.equivalent("r.npz", b"abc", b"abd")
    assert not equivalence.equivalent("r.json", b"{", b"{}")
    assert not equivalence.equivalent("f.png", b"not a png", b"not a png either")


def test_the_writer_keeps_an_equivalent_file_and_replaces_a_changed_one(tmp_path, capsys):
    out = tmp_path / "out"
    first = {"a.json": _j({"x": 1.0}).decode(), "b.json": _j({"x": 2.0}).decode()}
    OutputSet(out, files=("a.json", "b.json")).write(first)
    before = (out / "a.json").read_bytes()
    outs = OutputSet(out, files=("a.json", "b.json"))
    outs.write({"a.json": _j({"x": 1.0 + 1e-13}).decode(), "b.json": _j({"x": 2.5}).decode()})
    assert (out / "a.json").read_bytes() == before
    assert json.loads((out / "b.json").read_text()) == {"x": 2.5}
    assert outs.kept_equivalent == ["a.json"]
    assert "kept 1 existing file(s)" in capsys.readouterr().err
    OutputSet(out, files=("a.json",), keep_equivalent=False).write({"a.json": _j({"x": 1.0 + 1e-13}).decode()})
    assert json.loads((out / "a.json").read_text()) == {"x": 1.0 + 1e-13}


def test_the_writer_keeps_equivalent_files_inside_an_owned_folder(tmp_path):
    out = tmp_path / "out"
    with OutputSet(out, subdirs=("figures",)).staging() as st:
        st.mkdir("figures")
        st.write_bytes("figures/f.png", _png())
    old = (out / "figures" / "f.png").read_bytes()
    with OutputSet(out, subdirs=("figures",)).staging() as st:
        st.mkdir("figures")
        st.write_bytes("figures/f.png", _png(y_shift=3e-15))
    assert (out / "figures" / "f.png").read_bytes() == old


# ----------------------------------------------------------------------------- LQR at extreme speeds
@pytest.mark.parametrize("v_r", [1e-38, 1e-7, 2e6, 1e300])
def test_lqr_extreme_design_points_are_refused_by_the_point_alone(v_r):
    from toolbox.design.gains import DesignError, design_kinematic_gains

    with pytest.raises(DesignError, match="double precision can resolve"):
        design_kinematic_gains(v_r=v_r, method="lqr")


@pytest.mark.parametrize("v_r", [1e-6, 0.5, 1e6])
def test_lqr_design_points_inside_the_range_design(v_r):
    from toolbox.design.gains import design_kinematic_gains

    g = design_kinematic_gains(v_r=v_r, method="lqr")
    assert g.k1 > 0 and g.k2 > 0 and g.k3 > 0


# ----------------------------------------------------------------------------- a pipeline on both paths
_PERTURB_SITE = "import numpy as np\n" + _PERTURB


@pytest.mark.slow
def test_verify_and_linearize_outputs_stay_untouched_on_the_other_dispatch_path(tmp_path, run_cli_subprocess,
                                                                             monkeypatch):
    """What `make check-reproducible` does for the whole study, on two commands: run them, then run
    them again into the same --out with NumPy's other SIMD path forced and, on top, every NumPy
    transcendental ufunc moved one ULP (an AVX-512 SVML kernel's kind of difference); no committed
    kind of file may change its bytes."""
    env_other = _other_dispatch_env()
    assert env_other is not None
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_PERTURB_SITE)
    forced = env_other.get("NPY_DISABLE_CPU_FEATURES")
    env_other = {"PYTHONPATH": os.pathsep.join([str(ROOT), str(site)]),
                 **({"NPY_DISABLE_CPU_FEATURES": forced} if forced else {})}
    base_env = {k: v for k, v in os.environ.items() if not (k == "NPY_DISABLE_CPU_FEATURES" and not forced)}
    probe = subprocess.run([sys.executable, "-c", "import numpy as np; print(type(np.sin).__name__)"],
                           env={**base_env, **env_other}, capture_output=True, text=True, cwd=tmp_path)
    assert probe.stdout.strip() == "_Moved", probe.stderr  # the perturbation is in effect in the runs
    commands = [["verify", "--scenario", "ellipse", "--controller", "nn", "--samples", "2000", "--starts", "1"],
                ["linearize"]]
    outs = [tmp_path / "verify", tmp_path / "control"]
    for argv, out in zip(commands, outs):
        r = run_cli_subprocess([*argv, "--out", out], timeout=900)
        assert r.code == 0, r.stderr
    before = {p: p.read_bytes() for o in outs for p in sorted(o.rglob("*")) if p.is_file()
              and p.name != "provenance.json"}
    assert any(p.suffix == ".png" for p in before) and any(p.suffix == ".json" for p in before)
    if not forced:  # this test runs on the forced path itself: the second runs take the default one
        monkeypatch.delenv("NPY_DISABLE_CPU_FEATURES", raising=False)
    for argv, out in zip(commands, outs):
        r = run_cli_subprocess([*argv, "--out", out], env=env_other, timeout=900)
        assert r.code == 0, r.stderr
    after = {p: p.read_bytes() for p in before}
    changed = [str(p.relative_to(tmp_path)) for p in before if before[p] != after[p]]
    assert not changed, changed


def test_parquet_tables_by_column():
    import pyarrow as pa  # the test extra installs it (requirements.lock)
    import pyarrow.parquet as pq

    def table(x, names=("nn", "kinematic")):
        buf = io.BytesIO()
        pq.write_table(pa.table({"controller": list(names), "iae": x, "n": [1, 2]}), buf)
        return buf.getvalue()
    base = table([0.1234567890123, 2.0])
    assert equivalence.equivalent("c.parquet", base, table([0.1234567890123 * (1 + 1e-13), 2.0]))
    assert not equivalence.equivalent("c.parquet", base, table([0.1235, 2.0]))
    assert not equivalence.equivalent("c.parquet", base, table([0.1234567890123, 2.0], names=("nn", "lqr")))
