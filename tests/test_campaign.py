"""Robustness campaigns (issue 11): spec validation, seeded paired draws, the chunked runner, resume,
the streaming metrics against the trajectory metrics, the table and the report's worst-sample files."""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from toolbox.errors import UsageError
from toolbox.studies import campaign as C
from toolbox.studies import sampling

# a short line: 1.5 s, the friction step moved into it and sampled; mass, inertia, friction, pose varied
SMALL = {
    "name": "small",
    "scenario": "line",
    "controllers": ["nn", "computed-torque"],
    "sample": {"method": "sobol", "seed": 7, "runs": 10, "chunk": 4},
    "vary": {
        "T": {"dist": "fixed", "value": 1.5},
        "mass": {"keys": ["params.m"], "dist": "uniform", "low": 0.7, "high": 1.3, "mode": "scale"},
        "params.I": {"dist": "lognormal", "median": 5.0, "sigma": 0.1, "low": 3.5, "high": 6.5},
        "friction": {"keys": ["friction.f1", "friction.f2"], "dist": "uniform", "low": 0.0, "high": 2.0,
                     "mode": "scale"},
        "friction.step.time": {"dist": "uniform", "low": 0.3, "high": 1.2},
        "initial.theta": {"dist": "normal", "mean": 0.0, "std": 0.1, "low": -0.3, "high": 0.3, "mode": "offset"},
    },
}


def _spec(**changes):
    raw = copy.deepcopy(SMALL)
    for k, v in changes.items():
        raw[k] = v
    return raw


def _frames_equal(a, b) -> None:
    """Bit-for-bit equality of two campaign tables (NaN == NaN)."""
    assert list(a.columns) == list(b.columns)
    for col in a.columns:
        x, y = a[col].to_numpy(), b[col].to_numpy()
        if x.dtype.kind == "f":
            assert np.array_equal(x.view(np.uint64), y.view(np.uint64)), col
        else:
            assert (x == y).all(), col


# --------------------------------------------------------------------------- the spec


def test_invalid_spec_names_every_problem_at_once():
    raw = _spec(controllers=["nn", "no-such-controller"])
    raw["sample"] = {"method": "latin", "runs": 0, "bogus": 1}
    raw["vary"] = {
        "params.mass": {"dist": "uniform", "low": 1.0, "high": 2.0},          # unknown scenario key
        "params.m": {"dist": "normal", "mean": 10.0, "std": 1.0},             # mass <= 0 with positive probability
        "params.I": {"dist": "gauss", "mean": 5.0},                           # unknown distribution
        "params.R": {"dist": "uniform", "low": 0.6, "high": 0.4},             # low >= high
        "initial.x": {"dist": "uniform", "low": 0.0, "high": 1.0, "mode": "relative"},  # unknown mode
    }
    with pytest.raises(UsageError) as exc:
        C.load_spec(raw)
    text = "\n".join(exc.value.problems)
    for needle in ("no-such-controller", "latin", "sample.runs", "sample.bogus",
                   "params.mass is not a parameter of the models run",
                   "vary.params.m' can set params.m = -1e+300", "gauss", "low = 0.6 must be < high = 0.4",
                   "relative"):
        assert needle.replace("'", "") in text.replace("'", ""), (needle, text)


def test_bounds_decide_whether_a_parameter_can_become_non_physical():
    ok = _spec()
    ok["vary"] = {**ok["vary"], "params.m": {"dist": "normal", "mean": 10.0, "std": 1.0, "low": 5.0, "high": 15.0}}
    ok["vary"].pop("mass")
    C.load_spec(ok)  # a lower bound > 0 (and an upper one: without it a mass beyond 1e9 kg has positive probability)
    unbounded = _spec()
    unbounded["vary"] = {**unbounded["vary"], "params.m": {"dist": "normal", "mean": 10.0, "std": 1.0, "low": 5.0}}
    unbounded["vary"].pop("mass")
    with pytest.raises(UsageError, match="beyond 1e.09 in magnitude"):
        C.load_spec(unbounded)
    zero = _spec()
    zero["vary"] = {**zero["vary"], "mass": {"keys": ["params.m"], "dist": "uniform", "low": 0.0, "high": 1.3,
                                             "mode": "scale"}}
    with pytest.raises(UsageError, match="params.m must be > 0"):  # m = 0 at the end of the support
        C.load_spec(zero)
    late = _spec()
    late["vary"] = {**late["vary"], "friction.step.time": {"dist": "uniform", "low": 0.3, "high": 2.0}}
    with pytest.raises(UsageError, match="after the final time"):  # beyond T = 1.5 with positive probability
        C.load_spec(late)


def test_cli_bad_spec_exits_2_naming_every_problem(run_cli, tmp_path):
    spec = tmp_path / "bad.toml"
    spec.write_text('scenario = "line"\ncontrollers = ["nn", "nope"]\n[sample]\nruns = 5\n'
                    '[vary."params.m"]\ndist = "normal"\nmean = 10.0\nstd = 1.0\n')
    r = run_cli(["campaign", str(spec), "--out", str(tmp_path / "out"), "--workers", "0",
                 "--scheduler", "yarn"])
    assert r.code == 2, r.stderr
    assert "Traceback" not in r.stderr
    for needle in ("nope", "params.m must be > 0", "--workers", "yarn"):
        assert needle in r.stderr, (needle, r.stderr)
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- draws


@pytest.mark.parametrize("method", sampling.METHODS)
def test_draws_are_seeded_within_their_support_and_paired(method):
    spec = C.load_spec(_spec(sample={"method": method, "seed": 3, "runs": 64}))
    drawn, values = C.draws(spec, 0)
    again, _ = C.draws(C.load_spec(_spec(sample={"method": method, "seed": 3, "runs": 64})), 0)
    other, _ = C.draws(C.load_spec(_spec(sample={"method": method, "seed": 4, "runs": 64})), 0)
    for name, x in drawn.items():
        assert np.array_equal(x, again[name])
        v = next(v for v in spec.scenarios[0].vary if v.name == name)
        lo, hi = v.dist.support()
        assert np.all((x >= lo) & (x <= hi)), name
    assert not np.array_equal(drawn["mass"], other["mass"])
    np.testing.assert_allclose(values["params.m"], 10.0 * drawn["mass"], rtol=0, atol=0)
    np.testing.assert_allclose(values["friction.f2"], 0.5 * drawn["friction"], rtol=0, atol=0)
    # paired: the variations of a chunk are the same object for every controller
    ts = C.tasks(spec)
    by_chunk = {}
    for t in ts:
        by_chunk.setdefault(t.chunk, []).append(t)
    for group in by_chunk.values():
        assert [t.controller for t in group] == list(spec.controllers)
        assert all(t.variations == group[0].variations for t in group)


def test_distribution_shapes():
    u = np.linspace(0.0, 1.0, 10001)
    n = sampling.Normal(1.0, 2.0, -1.0, 2.0).ppf(u)
    assert n.min() >= -1.0 and n.max() <= 2.0 and np.all(np.diff(n) >= 0)
    ln = sampling.LogNormal(5.0, 0.5).ppf(u)
    assert np.all(ln > 0) and np.all(np.isfinite(ln))
    assert abs(np.median(ln) - 5.0) < 1e-3
    ch = sampling.Choice((1.0, 2.0, 4.0), (1.0, 0.0, 3.0)).ppf(u)
    assert set(np.unique(ch)) == {1.0, 4.0}
    assert abs((ch == 4.0).mean() - 0.75) < 1e-3
    assert sampling.Normal(0.0, 1.0).probes() == [-1e300, 1e300]
    assert sampling.LogNormal(1.0, 1.0).probes()[0] > 0


def test_controllers_keep_their_nominal_model_unless_asked():
    spec = C.load_spec(_spec())
    assert spec.nominal == "base"
    # computed-torque's law uses m and I: it keeps the base values; nn's law does not use them
    assert spec.controller_options(0, "computed-torque") == {"controller_params": {"m": 10.0, "I": 5.0}}
    assert spec.controller_options(0, "nn") == {}
    oracle = C.load_spec(_spec(controllers=["computed-torque-oracle"]))
    assert oracle.controller_options(0, "computed-torque-oracle") == {}  # an oracle sees the true values
    assert C.load_spec(_spec(nominal="sampled")).controller_options(0, "computed-torque") == {}
    with pytest.raises(UsageError, match="nominal: unknown value"):
        C.load_spec(_spec(nominal="true"))


def test_progress_bar_only_on_a_terminal_outside_ci(monkeypatch):
    import io
    import sys

    class Tty(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setattr(sys, "stderr", Tty())
    monkeypatch.delenv("CI", raising=False)
    assert not C._progress(10, quiet=False).disable
    assert C._progress(10, quiet=True).disable
    monkeypatch.setenv("CI", "true")
    assert C._progress(10, quiet=False).disable
    monkeypatch.delenv("CI")
    monkeypatch.setattr(sys, "stderr", io.StringIO())  # not a terminal
    assert C._progress(10, quiet=False).disable


def test_tasks_hold_only_their_samples():
    spec = C.load_spec(_spec(sample={"method": "random", "seed": 1, "runs": 1000, "chunk": 256}))
    ts = C.tasks(spec)
    assert [t.n for t in ts if t.controller == "nn"] == [256, 256, 256, 232]
    _, values = C.draws(spec, 0)
    last = [t for t in ts if t.controller == "nn"][-1]
    assert last.variations[-1] == {k: float(v[-1]) for k, v in values.items()}


# --------------------------------------------------------------------------- running


@pytest.mark.slow
def test_streaming_metrics_equal_the_trajectory_metrics():
    """The campaign's engine against full trajectories + compute_metrics: 1e-12 relative."""
    spec = C.load_spec(_spec())
    fast = C.run_campaign(spec).to_pandas()
    ref = C.run_campaign(spec, engine="trajectory").to_pandas()
    assert len(fast) == 20
    for m in C.FLOAT_METRICS:
        a, b = fast[m].to_numpy(), ref[m].to_numpy()
        assert np.array_equal(np.isnan(a), np.isnan(b)), m
        ok = ~np.isnan(b)
        np.testing.assert_allclose(a[ok], b[ok], rtol=1e-12, atol=0, err_msg=m)
    assert (fast["status"] == ref["status"]).all()
    assert (fast["diverged"] == ref["diverged"]).all()


@pytest.mark.slow
def test_streaming_and_trajectory_agree_on_divergence():
    raw = _spec(sample={"method": "random", "seed": 2, "runs": 12, "chunk": 12})
    raw["vary"] = {**raw["vary"], "dt": {"dist": "fixed", "value": 0.05},
                   "gains.k2": {"dist": "choice", "values": [3.0, 30.0, 300.0]}}
    spec = C.load_spec(raw)
    fast = C.run_campaign(spec).to_pandas()
    ref = C.run_campaign(spec, engine="trajectory").to_pandas()
    assert 0 < fast["diverged"].sum() < len(fast)  # both kinds of run are compared
    assert (fast["status"] == ref["status"]).all() and (fast["diverged"] == ref["diverged"]).all()
    np.testing.assert_array_equal(fast["diverged_at"].to_numpy(), ref["diverged_at"].to_numpy())
    for m in C.FLOAT_METRICS:
        a, b = fast[m].to_numpy(), ref[m].to_numpy()
        assert np.array_equal(np.isnan(a), np.isnan(b)), m
        np.testing.assert_allclose(a[~np.isnan(b)], b[~np.isnan(b)], rtol=1e-12, atol=0, err_msg=m)


@pytest.mark.slow
def test_resume_after_a_kill_gives_the_uninterrupted_table_bit_for_bit(tmp_path):
    spec = C.load_spec(_spec())
    fresh = C.run_campaign(spec, work_dir=tmp_path / "fresh").to_pandas()
    work = tmp_path / "killed"
    with pytest.raises(RuntimeError, match="injected failure after 2 chunks"):
        C.run_campaign(spec, work_dir=work, _fail_after_chunks=2)
    assert len(list((work / "chunks").rglob("*.npz"))) == 2
    resumed = C.run_campaign(spec, work_dir=work, resume=True)
    assert resumed.timings["chunks_reused"] == 2
    assert resumed.timings["chunks_run"] == len(C.tasks(spec)) - 2
    _frames_equal(resumed.to_pandas(), fresh)
    # a changed spec is refused, naming the reason; without --resume it starts over
    changed = C.load_spec(_spec(sample={**SMALL["sample"], "seed": 8}))
    with pytest.raises(UsageError, match="belong to another campaign"):
        C.run_campaign(changed, work_dir=work, resume=True)
    again = C.run_campaign(spec, work_dir=work, resume=True)
    assert again.timings["chunks_run"] == 0
    _frames_equal(again.to_pandas(), fresh)


def test_resume_after_a_code_change_is_refused(tmp_path, monkeypatch):
    """The chunk manifest records the toolbox source's digest: chunks computed by other code are
    not mixed with this code's (refused, naming the reason); without resume the campaign starts
    over; a manifest from before the digest existed is refused too."""
    import json

    from toolbox.studies import chunks as store

    spec = C.load_spec(_spec(sample={**SMALL["sample"], "runs": 4}, vary={k: SMALL["vary"][k] for k in ("T", "mass", "friction.step.time")}))
    work = tmp_path / "w"
    with pytest.raises(RuntimeError, match="injected failure"):
        C.run_campaign(spec, work_dir=work, _fail_after_chunks=1)
    manifest = json.loads((work / "chunks" / store.MANIFEST).read_text())
    assert manifest["source_sha256"] == store.source_digest() and len(manifest["source_sha256"]) == 64
    # the digest is that of the files (an independent hash of toolbox/ and derivation/ sources)
    import hashlib

    import casadi

    root = Path(C.__file__).resolve().parents[2]
    h = hashlib.sha256()
    for f in sorted([*root.glob("toolbox/**/*.py"), *root.glob("toolbox/scenarios/*.toml"),
                     *root.glob("derivation/**/*.py")]):
        if "__pycache__" not in f.parts:
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    h.update(f"casadi {casadi.__version__}".encode())
    assert manifest["source_sha256"] == h.hexdigest()
    monkeypatch.setattr(store, "source_digest", lambda: "f" * 64)  # "the code changed"
    with pytest.raises(UsageError, match="another version of the toolbox's source"):
        C.run_campaign(spec, work_dir=work, resume=True)
    fresh = C.run_campaign(spec, work_dir=work)  # no --resume: starts over with this code
    assert fresh.timings["chunks_reused"] == 0
    assert json.loads((work / "chunks" / store.MANIFEST).read_text())["source_sha256"] == "f" * 64
    again = C.run_campaign(spec, work_dir=work, resume=True)
    assert again.timings["chunks_run"] == 0
    _frames_equal(again.to_pandas(), fresh.to_pandas())
    manifest = json.loads((work / "chunks" / store.MANIFEST).read_text())
    (work / "chunks" / store.MANIFEST).write_text(json.dumps({**manifest, "format": 1}))
    with pytest.raises(UsageError, match="older toolbox"):
        C.run_campaign(spec, work_dir=work, resume=True)


@pytest.mark.slow
def test_local_threads_and_workers_give_the_same_table():
    spec = C.load_spec(_spec())
    one = C.run_campaign(spec, workers=1, threads=1).to_pandas()
    two = C.run_campaign(spec, workers=2, threads=2).to_pandas()
    _frames_equal(one, two)


@pytest.mark.slow
def test_dask_local_cluster_equals_the_local_run():
    pytest.importorskip("dask.distributed")  # the cluster extra (in the test tier)
    spec = C.load_spec(_spec())
    local = C.run_campaign(spec).to_pandas()
    dask = C.run_campaign(spec, scheduler="dask", workers=2, dask_processes=False).to_pandas()
    _frames_equal(dask, local)
    # an existing cluster by its address (what `dask scheduler` + `dask worker tcp://...` give)
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp",
                      dashboard_address=":0") as cluster:
        assert cluster.scheduler_address.startswith("tcp://")
        remote = C.run_campaign(spec, scheduler=cluster.scheduler_address, workers=2).to_pandas()
    _frames_equal(remote, local)


# --------------------------------------------------------------------------- the command


@pytest.mark.slow
def test_cli_writes_the_table_and_the_worst_samples_reproduce(run_cli, tmp_path):
    import pandas as pd

    from toolbox.core.jsonio import loads

    spec_file = tmp_path / "small.toml"
    from toolbox.report.campaign import _toml_value

    lines = [f"name = {_toml_value(SMALL['name'])}", f"scenario = {_toml_value(SMALL['scenario'])}",
             f"controllers = {_toml_value(SMALL['controllers'])}", "[sample]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in SMALL["sample"].items()]
    for name, t in SMALL["vary"].items():
        lines.append(f'[vary."{name}"]')
        lines += [f"{k} = {_toml_value(v)}" for k, v in t.items()]
    spec_file.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    (out).mkdir()
    (out / "mine.txt").write_text("user file")
    r = run_cli(["campaign", str(spec_file), "--out", str(out), "--keep-worst", "2", "--quiet"])
    assert r.code == 0, r.stderr
    assert r.stderr == ""  # no progress bar: --quiet (and stderr is not a terminal)
    assert (out / "mine.txt").read_text() == "user file"
    df = pd.read_parquet(out / "campaign.parquet")
    csv = pd.read_csv(out / "campaign.csv")
    assert len(df) == 20 and list(df.columns) == list(csv.columns)
    for m in C.FLOAT_METRICS:
        np.testing.assert_array_equal(df[m].to_numpy(), csv[m].to_numpy())
    doc = loads((out / "campaign.json").read_text())
    assert doc["seed"] == 7 and doc["rows"] == 20 and "timings" not in json.dumps(doc)
    assert "timings_s" in loads((out / "provenance.json").read_text())
    md = (out / "report.md").read_text()
    assert "## Headlines" in md and "Spearman" in md and "bootstrap" in md
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and 'src="figures/' not in html
    # each worst sample: the file reproduces the campaign's row under every controller
    worst = doc["worst"]["line"]
    assert len(worst) == 2
    import shlex

    for item in worst:
        for ctrl in SMALL["controllers"]:
            argv = shlex.split(item["commands"][ctrl])
            assert argv[:3] == ["python", "-m", "toolbox"] and argv[5] == item["file"]
            argv[5] = str(out / item["file"])
            if ctrl == "computed-torque":  # its nominal model keeps the base mass (nominal = "base")
                assert "controller_params.m=10.0" in argv
            s = run_cli(argv[3:])
            assert s.code == 0, s.stderr
            got = json.loads(s.stdout)
            row = df[(df["sample"] == item["sample"]) & (df["controller"] == ctrl)].iloc[0]
            for m in C.FLOAT_METRICS:
                if got[m] is None:
                    assert math.isnan(row[m])
                else:
                    assert got[m] == pytest.approx(row[m], rel=1e-12, abs=0), (m, ctrl)
    # the same command again (resumed): the deterministic files are byte-identical
    before = {n: (out / n).read_bytes() for n in ("campaign.parquet", "campaign.csv", "campaign.json", "report.md")}
    r2 = run_cli(["campaign", str(spec_file), "--out", str(out), "--keep-worst", "2", "--quiet", "--resume"])
    assert r2.code == 0, r2.stderr
    assert "0 chunks run" in r2.stdout
    for n, data in before.items():
        assert (out / n).read_bytes() == data, n


@pytest.mark.parametrize("name", ["line", "ellipse", "circle"])
def test_scenario_toml_round_trips_every_builtin_scenario(name, tmp_path):
    from toolbox.model.scenario import load_scenario
    from toolbox.report.campaign import scenario_toml

    scn = load_scenario(name).with_overrides({"params.m": 10.123456789012345, "initial.theta": -0.1})
    path = tmp_path / f"{name}.toml"
    path.write_text(scenario_toml(scn.to_dict(), header="a header\nover two lines"))
    back = load_scenario(path)
    assert back == scn
    assert back.to_dict() == scn.to_dict()


# --------------------------------------------------------------------------- user models

TOOL_ROOT = Path(__file__).resolve().parents[1]
TOOL_ROUTE = TOOL_ROOT / "examples" / "robots" / "tool_point_route.toml"


@pytest.mark.slow
def test_campaign_with_a_user_model(run_cli, run_cli_subprocess, tmp_path):
    """``campaign --model path/to/robot.py:function`` (relative to the working directory, as
    simulate takes it): every row equals simulate + compute_metrics of the same sample on that
    model; the model's content is in the spec digest; a worker process without the model
    registered loads it from its (absolute) reference and gives the same numbers; the worst
    samples' commands name the model; a bad reference exits 2 with the others' problems."""
    import os
    import pickle
    import subprocess
    import sys

    import pandas as pd

    from toolbox.analysis.metrics import compute_metrics
    from toolbox.model.loader import resolve_model
    from toolbox.sim.simulate import simulate

    spec_file = tmp_path / "tool.toml"
    spec_file.write_text(f'''name = "tool"
scenario = "{TOOL_ROUTE}"
controllers = ["nn", "kinematic"]
[sample]
runs = 3
chunk = 2
seed = 3
[vary."params.J"]
dist = "uniform"
low = 0.08
high = 0.12
[vary."initial.x"]
dist = "uniform"
low = -0.05
high = 0.05
mode = "offset"
''')
    ref = os.path.relpath(TOOL_ROOT / "examples" / "robots" / "tool_point.py", Path.cwd()) + ":robot"
    handle = resolve_model(str(TOOL_ROOT / "examples" / "robots" / "tool_point.py") + ":robot")
    out = tmp_path / "out"
    r = run_cli(["campaign", str(spec_file), "--model", ref, "--out", out, "--quiet", "--keep-worst", "1"])
    assert r.code == 0, r.stderr
    df = pd.read_parquet(out / "campaign.parquet")
    assert len(df) == 6
    doc = json.loads((out / "campaign.json").read_text())
    assert doc["spec"]["models"]["plant_model"]["handle"] == handle
    assert doc["spec"]["models"]["controller_model"]["reference"].startswith("/")
    spec = C.load_spec(spec_file, models={"plant_model": ref, "controller_model": ref})
    import dataclasses

    other = {k: (r0, "tool-point@000000000000") for k, (r0, _) in spec.models.items()}
    assert spec.digest != dataclasses.replace(spec, models=other).digest  # a changed model: another campaign
    _, values = C.draws(spec, 0)
    for _, row in df.iterrows():
        over = {k: float(values[k][row["sample"]]) for k in values}
        res = simulate(scenario=str(TOOL_ROUTE), controller=row["controller"], plant_model=handle,
                       controller_model=handle, overrides=over)
        m = compute_metrics(res)
        for name in C.FLOAT_METRICS:
            if m[name] is None:
                assert math.isnan(row[name]), name
            else:
                assert row[name] == pytest.approx(m[name], rel=1e-10, abs=1e-13), name
    worst = json.loads((out / "campaign.json").read_text())["worst"]
    cmd = next(iter(worst.values()))[0]["commands"]["nn"]
    assert "--plant-model" in cmd and "tool_point.py:robot" in cmd
    # a worker process (nothing registered there): the task resolves the model from its reference
    task = C.tasks(spec)[0]
    assert task.models == {handle: str(TOOL_ROOT / "examples" / "robots" / "tool_point.py") + ":robot"}
    blob = tmp_path / "task.pkl"
    blob.write_bytes(pickle.dumps(task))
    code = ("import pickle, sys, numpy as np; from toolbox.studies import campaign as C; "
            "t = pickle.load(open(sys.argv[1], 'rb')); out = C.run_chunk(t); "
            "np.savez(sys.argv[2], **out)")
    env = {**os.environ, "PYTHONPATH": str(TOOL_ROOT)}
    proc = subprocess.run([sys.executable, "-c", code, str(blob), str(tmp_path / "w.npz")], env=env,
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    here = C.run_chunk(task)
    with np.load(tmp_path / "w.npz") as z:
        for name in C.FLOAT_METRICS:
            np.testing.assert_array_equal(z[name], here[name])
    # a bad reference: exit 2, named, with the spec's other problems
    bad = run_cli(["campaign", str(spec_file), "--plant-model", "nowhere.py:robot", "--runs", "0",
                   "--out", tmp_path / "bad"])
    assert bad.code == 2
    assert "nowhere.py" in bad.stderr and "--runs" in bad.stderr


# --------------------------------------------------------------------------- solver controllers (NMPC)

SOLVER = {
    "name": "solver",
    "scenario": "line",
    "controllers": ["nn", "nmpc"],
    "sample": {"method": "random", "seed": 11, "runs": 3, "chunk": 2},
    "vary": {
        "T": {"dist": "fixed", "value": 0.5},
        "friction.step.time": {"dist": "uniform", "low": 0.1, "high": 0.4},
        "mass": {"keys": ["params.m"], "dist": "uniform", "low": 0.8, "high": 1.2, "mode": "scale"},
    },
}


@pytest.mark.slow
def test_a_solver_controller_runs_sample_by_sample_with_the_same_metrics(tmp_path):
    """A controller with engine "solver" (nmpc) cannot be compiled into the lane engine: its
    campaign rows come from simulate + compute_metrics of the same samples (checked against
    simulate() run here), with the progress reported per run, and resume gives the
    uninterrupted table bit for bit."""
    from toolbox.analysis.metrics import compute_metrics
    from toolbox.model.controllers import get_controller
    from toolbox.sim.simulate import simulate

    assert get_controller("nmpc").engine == "solver" and C.solver_controller("nmpc")
    assert not C.solver_controller("nn")
    spec = C.load_spec(SOLVER)
    fresh = C.run_campaign(spec, work_dir=tmp_path / "fresh")
    df = fresh.to_pandas()
    assert len(df) == 6 and set(df["controller"]) == {"nn", "nmpc"}
    _, values = C.draws(spec, 0)
    opts = spec.controller_options(0, "nmpc")
    for s in range(3):
        over = {k: float(values[k][s]) for k in values}
        m = compute_metrics(simulate(scenario="line", controller="nmpc", overrides=over, **opts))
        row = df[(df["sample"] == s) & (df["controller"] == "nmpc")].iloc[0]
        for name in C.FLOAT_METRICS:
            if m[name] is None:
                assert math.isnan(row[name]), name
            else:
                assert row[name] == pytest.approx(m[name], rel=1e-12, abs=0), name
        assert bool(row["diverged"]) == m["diverged"]
    # per-run progress of a solver task (the compiled tasks report per chunk)
    task = next(t for t in C.tasks(spec) if t.controller == "nmpc")
    calls: list[int] = []
    C.run_chunk(task, calls.append)
    assert calls == [1] * task.n
    # the trajectory engine takes the same route for it
    traj = C.run_campaign(spec, engine="trajectory").to_pandas()
    sel = traj["controller"] == "nmpc"
    _frames_equal(traj[sel].reset_index(drop=True), df[df["controller"] == "nmpc"].reset_index(drop=True))
    # resume after a kill
    work = tmp_path / "killed"
    with pytest.raises(RuntimeError, match="injected failure"):
        C.run_campaign(spec, work_dir=work, _fail_after_chunks=2)
    resumed = C.run_campaign(spec, work_dir=work, resume=True)
    assert resumed.timings["chunks_reused"] == 2
    _frames_equal(resumed.to_pandas(), df)


def test_paired_headline_names_the_agreed_sides_and_the_largest_difference_by_size():
    """The campaign's paired-IAE headline: a side where the CI, the median and the share agree, 'not
    different' where none points anywhere, and 'the largest' is the largest agreed |median| whatever its
    sign (here +0.9 against b, not -0.2 against a).  (Synthetic numbers; the disagreeing case is in
    tests/test_campaign_headlines.py.)"""
    from toolbox.report.campaign import _headlines

    summ = [{"scenario": "line", "controller": c, "divergence_rate": 0.0} for c in ("nn", "a", "b", "c")]
    pairs = [
        {"scenario": "line", "metric": "iae_position", "pairs": 64, "baseline": "a", "mean": -0.2,
         "ci_low": -0.3, "ci_high": -0.1, "median": -0.2, "nn_lower": 0.9},
        {"scenario": "line", "metric": "iae_position", "pairs": 64, "baseline": "b", "mean": 0.9,
         "ci_low": 0.5, "ci_high": 1.3, "median": 0.9, "nn_lower": 0.1},
        {"scenario": "line", "metric": "iae_position", "pairs": 64, "baseline": "c", "mean": 0.0,
         "ci_low": -0.1, "ci_high": 0.2, "median": 0.0, "nn_lower": 0.5},
    ]
    texts = [h.text for h in _headlines(summ, pairs, {"divergence": "#d", "paired": "#p", "summary": "#s"})]
    [paired] = [t for t in texts if t.startswith("line: by the paired IAE")]
    assert "`nn` is lower than `a`; higher than `b`; not different from `c`" in paired
    assert "disagree" not in paired and paired.endswith("the largest agreed difference is against `b`: median "
                                                          "0.9 m s higher.")
