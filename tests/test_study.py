"""The study's run plan and runner (toolbox.studies.study) against a synthetic simulator, and the
committed report against a fresh ``--quick`` run of the real one.

``fake_simulate`` is a small numpy stand-in for ``toolbox.sim.simulate.simulate`` (also used
by tests/test_report.py and tests/test_report_browser.py): the paper's controller
structure closed around ``diag(m, I) nudot = taubar - friction`` with explicit Euler,
so results have the shapes, events and rough behaviour of real runs at millisecond cost.
Like the simulator's results: weights only for a learning law (the model's 3 for the ``nn``
laws, ``9 n_h`` for ``fierro-lewis``: a two-layer network W, V; none otherwise), and for a
solver-engine controller (``nmpc*``) the torque held over its control period and a ``solver``
record per control step (``toolbox.sim.nmpc``'s keys) with the ``nmpc_solver`` summary in the
settings.
"""
from __future__ import annotations

import io
import json
import math
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from toolbox.errors import UsageError
from toolbox.model.controllers import CONTROLLERS, Controller, get_controller
from toolbox.sim.result import SimulationResult
from toolbox.studies.study import (
    MODEL_PARAMETERS,
    ProgressBar,
    RunSpec,
    learning_summary,
    lyapunov_summary,
    run_study,
    study_plan,
    available_controllers,
    controller_descriptions,
    true_parameters,
)

ROOT = Path(__file__).resolve().parent.parent
COMMITTED = ROOT / "reports" / "paper-study" / "metrics.json"

_FACTOR = {"nn": 1.0, "nn-printed": 0.6, "nn-literal": 0.8, "fierro-lewis": 0.9, "computed-torque": 1.4,
           "computed-torque-oracle": 1.5, "nmpc": 1.2, "nmpc-rti": 1.1, "nmpc-oracle": 1.3, "kinematic": 0.5,
           "ideal-kinematic": 2.0}


def _fake_solver_record(t: np.ndarray, H: int, method: str) -> tuple[dict, dict]:
    """``(result.solver, settings['nmpc_solver'])`` of a synthetic NMPC run: one solve every ``H``
    steps, all successful (the keys of toolbox.sim.nmpc.run_nmpc)."""
    k = np.arange(0, t.size - 1, H)
    solve_time = 2e-3 + 1e-4 * np.sin(k.astype(float))
    iterations = np.full(k.size, 1 if method == "rti" else 6, dtype=float)
    solver = "sqpmethod" if method == "rti" else "fatrop"
    record = {"t": t[k].copy(), "solve_time": solve_time, "iterations": iterations,
              "success": np.ones(k.size, dtype=bool), "status": ["Solve_Succeeded"] * k.size,
              "fallback": ["none"] * k.size, "solver": solver, "method": method, "note": "", "n_solves": int(k.size),
              "n_failed": 0}
    summary = {"solver": solver, "method": method, "note": "", "n_solves": int(k.size), "n_failed": 0,
               "fallbacks": {}, "solve_time_median_s": float(np.median(solve_time)),
               "solve_time_p99_s": float(np.percentile(solve_time, 99)), "solve_time_max_s": float(solve_time.max()),
               "iterations_median": float(np.median(iterations))}
    return record, summary


def fake_simulate(*, scenario, controller, plant_model="paper", controller_model="paper", robust="sign",
                  epsilon=0.05, gamma=None, control_period=None, plant="reduced", fail_on=(), diverge_on=(),
                  coarse=None, **_ignored) -> SimulationResult:
    """Synthetic closed loop (see the module docstring).  ``fail_on``/``diverge_on``: controller
    names or (scenario, controller) pairs that raise / diverge half-way; ``coarse``: use this dt."""
    if (scenario.name, controller) in fail_on or controller in fail_on:
        raise RuntimeError(f"synthetic failure of {scenario.name}/{controller}")
    if coarse is not None:
        scenario = scenario.with_overrides({"dt": coarse})
    t = scenario.time_grid()
    n, dt = t.size - 1, scenario.dt
    ref = scenario.reference.sample(t)
    g, p = scenario.gains, scenario.params
    ctrl = CONTROLLERS.get(controller)
    learns = ctrl is None or ctrl.learns
    fls = None
    if ctrl is not None and ctrl.family == "fierro_lewis":
        from toolbox.model.fierro_lewis import FierroLewisSettings

        fls = scenario.fierro_lewis if scenario.fierro_lewis is not None else FierroLewisSettings()
    H = 1  # steps per control period (a solver-engine controller holds its torque over one)
    if ctrl is not None and ctrl.engine == "solver":
        from toolbox.model.nmpc_settings import NMPCSettings

        H = max(1, int(round((scenario.nmpc or NMPCSettings()).control_period / dt)))
    f = _FACTOR.get(controller, 1.0)
    k4 = np.array(g.K4) * f
    kd = np.array(g.kd) * (0.0 if robust == "none" else 1.0)
    Gam = np.array(g.Gamma)
    W0 = fls.initial_weights() if fls is not None else np.asarray(g.W0, dtype=float)
    q = np.zeros((n + 1, 3))
    nu = np.zeros((n + 1, 2))
    W = np.zeros((n + 1, W0.size if learns else 0))
    vc = np.zeros((n + 1, 2))
    tau = np.zeros((n, 2))
    L = np.zeros(n + 1)
    q[0] = [scenario.initial.x, scenario.initial.y, scenario.initial.theta]
    nu[0] = [scenario.initial.v, scenario.initial.omega]
    W[0] = W0 if learns else W[0]
    vc_prev = None
    taubar = np.zeros(2)
    for k in range(n + 1):
        x, y, th = q[k]
        c, s = np.cos(th), np.sin(th)
        dx, dy = ref[k, 0] - x, ref[k, 1] - y
        e1, e2 = c * dx + s * dy, -s * dx + c * dy
        e3 = np.arctan2(np.sin(ref[k, 2] - th), np.cos(ref[k, 2] - th))
        vr, wr = ref[k, 3], ref[k, 4]
        vc[k] = [vr * np.cos(e3) + g.k1 * e1, wr + g.k2 * vr * e2 + g.k3 * vr * np.sin(e3)]
        ec = vc[k] - nu[k]
        L[k] = g.k1 * (e1**2 + e2**2) + 2 * g.k1 / g.k2 * (1 - np.cos(e3)) + 0.5 * (p.m * ec[0]**2 + p.I * ec[1]**2)
        if k == n:
            break
        vcd = np.zeros(2) if vc_prev is None else (vc[k] - vc_prev) / dt
        vc_prev = vc[k].copy()
        shape = np.tanh(ec / epsilon) if robust == "tanh" else np.sign(ec)
        W[k + 1] = W[k]
        if fls is not None:  # two layers: tau_bar = W^T sigma(V^T x) + K4 e_c, x = [1, v_c, vdot_c, nu]
            nh = fls.n_h
            Wm, V = W[k, :2 * nh].reshape(nh, 2), W[k, 2 * nh:].reshape(7, nh)
            xin = np.concatenate([[1.0], vc[k], vcd, nu[k]])
            sig = 1.0 / (1.0 + np.exp(-(V.T @ xin)))
            taubar = Wm.T @ sig + k4 * ec
            damp = fls.kappa_e * np.linalg.norm(ec)
            Wd = fls.F * (np.outer(sig, ec) - damp * Wm)
            Vd = fls.G * (np.outer(xin, sig * (1 - sig) * (Wm @ ec)) - damp * V)
            W[k + 1] = W[k] + dt * np.concatenate([Wd.reshape(-1), Vd.reshape(-1)])
        elif k % H == 0:  # (a solver-engine controller: a new torque once per control period)
            Y = np.array([[vcd[0], 0, 0], [0, vcd[1], -vcd[1]]])
            taubar = (Y @ W[k] if learns else 0.0) + k4 * ec + kd * shape
            if learns:
                W[k + 1] = W[k] + dt * Gam * (Y.T @ ec)
        tau[k] = [0.025 * taubar[0] + 0.05 * taubar[1], 0.025 * taubar[0] - 0.05 * taubar[1]]
        pp = scenario.params_at(t[k])
        fr = np.zeros(2) if scenario.friction is None else scenario.friction.levels(t[k]) * np.sign(nu[k])
        nu[k + 1] = nu[k] + dt * (taubar - fr) / np.array([pp.m, pp.I])
        q[k + 1] = q[k] + dt * np.array([nu[k, 0] * c, nu[k, 0] * s, nu[k, 1]])
    diverged_at = None
    if (scenario.name, controller) in diverge_on or controller in diverge_on:
        h = n // 2
        diverged_at = float(t[h])
        for a in (q, nu, W, vc, L):
            a[h:] = np.nan
        tau[h:] = np.nan
    settings = {"dt": dt, "robust": robust, "epsilon": epsilon}
    solver = None
    if fls is not None:
        settings["controller_settings"] = fls.to_table()
    if H > 1 or (ctrl is not None and ctrl.engine == "solver"):
        solver, settings["nmpc_solver"] = _fake_solver_record(t, H, "rti" if controller == "nmpc-rti" else "nlp")
        settings["control_period"] = H * dt
    return SimulationResult(
        scenario=scenario.name, controller=controller, t=t, q=q, nu=nu, W=W, tau=tau, reference=ref, vc=vc,
        extras={"L": L}, events=scenario.events, settings=settings,
        success=diverged_at is None, message="" if diverged_at is None else "state blew up",
        diverged_at=diverged_at, solver=solver)


def fake(**kw):
    """``fake_simulate`` with options bound (default: coarse dt = 0.05 for speed)."""
    kw.setdefault("coarse", 0.05)
    return partial(fake_simulate, **kw)


# --------------------------------------------------------------------------- the plan


def test_full_plan_covers_every_scenario_controller_and_ablation():
    plan = study_plan()
    keys = {s.key for s in plan}
    for sc in ("line", "circle", "ellipse"):
        for c in available_controllers():
            assert f"{sc}/{c}/baseline" in keys
            assert f"{sc}/{c}/dt=0.01" in keys  # (d) every controller at the coarse step
        for v in ("no-robust", "Gamma=0", "Gamma=10", "Gamma=100", "tanh-eps=0.01", "tanh-eps=0.05",
                  "zoh-100Hz", "d=0.1", "plant=com"):
            assert f"{sc}/nn/{v}" in keys, v
        for v in ("Gamma=0", "Gamma=10", "Gamma=100"):
            assert f"{sc}/nn-printed/{v}" in keys
    # one simulation per distinct setting; the nn baseline is the reference row of every ablation
    assert len({s.identity() for s in plan}) == len(plan)
    base = next(s for s in plan if s.key == "line/nn/baseline")
    assert {t for t, _ in base.tables} == {"main", "learning", "gamma", "robust", "step", "model"}
    zoh = next(s for s in plan if s.key == "line/nn/zoh-100Hz")
    assert zoh.settings()["control_period"] == 0.01 and zoh.settings()["overrides"] == {}
    gam = next(s for s in plan if s.key == "line/nn-printed/Gamma=100")
    assert gam.settings()["overrides"] == {"gains.Gamma": [100.0, 100.0, 100.0]}
    com = next(s for s in plan if s.key == "ellipse/computed-torque/plant=com")
    assert com.settings()["plant_model"] == "com" and com.settings()["controller_model"] == "paper"


def test_quick_plan_is_smaller_and_its_main_runs_are_the_full_plans_coarse_runs():
    full = {s.identity(): s for s in study_plan()}
    quick = study_plan(quick=True)
    assert len(quick) < len(full) / 1.5
    main = [s for s in quick if any(t == "main" for t, _ in s.tables)]
    assert len(main) == 3 * len(available_controllers())
    for s in main:
        assert s.settings()["overrides"]["dt"] == 0.01
        assert s.identity() in full, s.key  # same simulation as the full plan's (d) run
        assert full[s.identity()].variant == "dt=0.01"


def test_plan_selection_and_bad_names():
    plan = study_plan(["circle"], ["nn", "kinematic"])
    assert {s.scenario for s in plan} == {"circle"}
    assert {s.controller for s in plan} == {"nn", "kinematic"}
    with pytest.raises(UsageError) as exc:
        study_plan(["square"], ["nn", "pid"])
    msg = str(exc.value)
    assert "square" in msg and "pid" in msg and "line" in msg and "computed-torque" in msg


def _derived_phi(name):
    """phi and phi_base of a model: from the derivation's export (reports/derivation/derived.json)
    when present, else derived afresh."""
    import sympy as sp

    path = ROOT / "reports" / "derivation" / "derived.json"
    if path.is_file():
        q = json.loads(path.read_text())["models"][name]["quantities"]
        return sp.sympify(q["phi"]["srepr"]), sp.sympify(q["phi_base"]["srepr"])
    from derivation import models
    from derivation.derive import derive

    d = derive(getattr(models, name)())
    return d["phi"], d["phi_base"]


def test_true_parameters_match_the_derivation():
    """MODEL_PARAMETERS (phi and its identifiable combinations) against the derivation."""
    for name in ("paper", "com"):
        phi_s, base_s = _derived_phi(name)
        vals = {str(s): v for s, v in (("m", 10.0), ("I", 5.0), ("d", 0.1))}
        sub = {s: vals[str(s)] for s in phi_s.free_symbols | base_s.free_symbols}
        phi = np.array([float(x.subs(sub)) for x in phi_s])
        phi_base = np.array([float(x.subs(sub)) for x in base_s])
        np.testing.assert_allclose(true_parameters(name, 10.0, 5.0, 0.1), phi, rtol=1e-12)
        B = np.array(MODEL_PARAMETERS[name]["base_matrix"])
        np.testing.assert_allclose(B @ phi, phi_base, rtol=1e-12)
        assert len(MODEL_PARAMETERS[name]["phi"]) == len(phi)
        assert len(MODEL_PARAMETERS[name]["phi_base"]) == len(phi_base)


# --------------------------------------------------------------------------- running


def test_runner_records_failed_and_diverged_runs_without_stopping():
    plan = study_plan(["line", "circle"], ["nn", "kinematic", "computed-torque"], quick=True)
    study = run_study(plan, simulate=fake(fail_on=[("circle", "kinematic")], diverge_on=[("line", "computed-torque")]),
                      progress=False, quick=True)
    assert [r.spec for r in study.records] == plan
    failed = study.get("circle", "kinematic")
    assert failed.status == "failed" and "synthetic failure" in failed.message and failed.result is None
    assert failed.metrics["iae_position"] is None
    div = study.get("line", "computed-torque")
    assert div.status == "diverged" and div.metrics["diverged"] and div.metrics["iae_position"] is None
    ok = study.get("line", "nn")
    assert ok.status == "ok" and ok.metrics["iae_position"] > 0
    assert ok.learning["names"] == ["m", "I - m d^2"] and ok.learning["true"] == [10.0, 5.0]
    assert ok.lyapunov["L0"] > ok.lyapunov["L_final"]
    row = ok.as_row()
    json.dumps(row, allow_nan=False)
    assert row["id"] == "line/nn/baseline" and row["settings"]["controller"] == "nn"


def test_runner_records_fierro_lewis_and_nmpc_runs_with_their_shapes():
    """fierro-lewis's 9 n_h weights are not estimates of the model's phi (no learning summary, the
    weights are reported as they are); an NMPC run has no weights and its solver summary is kept
    in the run's simulator settings."""
    plan = study_plan(["circle"], ["fierro-lewis", "nmpc", "nmpc-rti", "nn"], quick=True)
    study = run_study(plan, simulate=fake(), progress=False, quick=True)
    fl, nmpc, rti = (study.get("circle", c) for c in ("fierro-lewis", "nmpc", "nmpc-rti"))
    assert {r.status for r in (fl, nmpc, rti)} == {"ok"}
    assert len(fl.metrics["weights_final"]) == 9 * 10 and fl.learning is None
    assert fl.simulator_settings["controller_settings"]["n_h"] == 10
    assert study.get("circle", "nn").learning is not None
    for rec, method in ((nmpc, "nlp"), (rti, "rti")):
        assert rec.metrics["weights_final"] == [] and rec.learning is None
        assert rec.simulator_settings["nmpc_solver"]["method"] == method
        assert rec.simulator_settings["nmpc_solver"]["n_solves"] == rec.result.solver["solve_time"].size > 0
    json.dumps([r.as_row() for r in study.records], allow_nan=False)


def test_learning_summary_after_payload_change():
    plan = [s for s in study_plan(["ellipse"], ["nn"], quick=True) if s.variant == "baseline"]
    study = run_study(plan, simulate=fake(), progress=False)
    rec = study.records[0]
    ln = learning_summary(rec.result, study.scenarios["ellipse"])
    assert ln["true"] == [7.5, 3.75]  # after the drop
    assert ln["before_event"]["true"] == [10.0, 5.0]
    est = rec.result.W[-1]
    assert ln["estimate"] == pytest.approx([est[0], est[1] - est[2]])


def test_lyapunov_summary_counts_growth():
    t = np.linspace(0, 1, 11)
    L = np.array([5, 4, 4.5, 3, 2, 2.5, 1, 0.5, 0.4, 0.3, 0.2])
    res = _stub_result(t, L)
    ly = lyapunov_summary(res)
    assert ly["increase_fraction"] == pytest.approx(2 / 10)
    assert ly["max_increase"] == pytest.approx(0.5)
    assert ly["L0"] == 5 and ly["L_final"] == 0.2


def _stub_result(t, L):
    n = t.size
    ref = np.zeros((n, 7))
    ref[:, 3] = 1
    return SimulationResult(scenario="s", controller="c", t=t, q=np.zeros((n, 3)), nu=np.zeros((n, 2)),
                            W=np.zeros((n, 0)), tau=np.zeros((n - 1, 2)), reference=ref, vc=np.zeros((n, 2)),
                            extras={"L": L}, events=(), settings={}, success=True, message="")


def test_batches_are_used_and_mapped_back_in_order():
    calls = []

    def batch(*, scenario, controller, variations, **kw):
        calls.append((controller, [dict(v) for v in variations]))
        return [fake_simulate(scenario=scenario.with_overrides(v), controller=controller, **kw) for v in variations]

    plan = study_plan(["circle"], ["nn"], quick=True)
    study = run_study(plan, simulate=fake(), simulate_batch=batch, progress=False, batch=True)
    assert any(len(v) > 1 for _, v in calls), "simulate_batch was not used for a group"
    for r in study.records:
        assert r.status == "ok"
        g = r.spec.overrides_dict().get("gains.Gamma")
        frozen = bool(np.all(r.result.W[-1] == r.result.W[0]))
        assert frozen == (g is not None and g[0] == 0.0), r.spec.key
        assert r.result.scenario == "circle"


def test_progress_bar_is_one_line_per_update_when_not_a_tty():
    buf = io.StringIO()
    bar = ProgressBar(4, stream=buf, width=8)
    for i in range(4):
        bar.update(1, f"run {i}")
    bar.close()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 4 and lines[-1].startswith("[########]   4/4")


def test_runspec_settings_are_json_and_identify_the_run():
    a = RunSpec("line", "nn", "x", (("robust", "tanh"),), (("dt", 0.01),))
    b = RunSpec("line", "nn", "other-name", (("robust", "tanh"),), (("dt", 0.01),))
    assert a.identity() == b.identity()
    assert json.loads(a.identity())["robust"] == "tanh"


# --------------------------------------------------------------------------- committed report


@pytest.mark.slow
def test_fresh_quick_run_reproduces_the_committed_report():
    """Decision: the committed full report contains every controller at dt = 1e-2 (ablation (d));
    the quick plan's main runs have exactly those settings (test above).  A fresh quick run
    (the plan of ``python -m toolbox study --quick``, through the same runner, without
    drawing the report) must reproduce the committed metrics of every run whose settings
    coincide.  Four controllers keep the test short."""
    committed = json.loads(COMMITTED.read_text())
    plan = study_plan(quick=True, controllers=["nn", "nn-printed", "computed-torque", "kinematic"])
    fresh = run_study(plan, progress=False, quick=True).rows()
    by_settings = {json.dumps(r["settings"], sort_keys=True): r for r in committed["runs"]}
    matched = 0
    for r in fresh:
        old = by_settings.get(json.dumps(r["settings"], sort_keys=True))
        if old is None:
            continue
        matched += 1
        assert r["status"] == old["status"], r["id"]
        for k, v in r["metrics"].items():
            w = old["metrics"][k]
            if isinstance(v, float) and isinstance(w, float):
                assert math.isclose(v, w, rel_tol=1e-6, abs_tol=1e-9), (r["id"], k, v, w)
            elif isinstance(v, list) and isinstance(w, list):
                np.testing.assert_allclose(v, w, rtol=1e-6, atol=1e-9, err_msg=f"{r['id']} {k}")
            else:
                assert v == w, (r["id"], k)
    assert matched >= 3 * 4, f"only {matched} runs of the quick plan found in the committed report"


def test_cli_rejects_bad_input_with_exit_code_2(capsys):
    from toolbox.__main__ import main

    assert main(["study", "--scenario", "square", "--out", "/nonexistent/never-written"]) == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'square'" in err and "valid: circle, ellipse, line" in err
    with pytest.raises(SystemExit) as exc:
        main(["study", "--help"])
    assert exc.value.code == 0
    assert "--quick" in capsys.readouterr().out


# --------------------------------------------------------------------------- the controller registry


def test_study_controllers_are_the_registry_in_the_committed_report_order():
    """The study reads the registry directly (no probing of attribute names, no fallback list):
    its controllers are the registry's, in the order of the committed report's main table."""
    committed = json.loads(COMMITTED.read_text())
    for sc in ("line", "circle", "ellipse"):
        main = [r["controller"] for r in committed["runs"]
                if r["scenario"] == sc and any(t[0] == "main" for t in r["tables"])]
        assert tuple(main) == available_controllers() == tuple(CONTROLLERS), sc
    desc = controller_descriptions()
    assert list(desc) == list(CONTROLLERS)
    for name, text in desc.items():
        assert text == " ".join(CONTROLLERS[name].description.split()) and "\n" not in text
    report = (ROOT / "reports" / "paper-study" / "report.md").read_text()
    for name in ("nn", "computed-torque-oracle", "ideal-kinematic"):
        assert f"- `{name}`: {desc[name]}" in report


def test_registry_entries_state_kind_and_dynamics():
    bounds = {n for n, c in CONTROLLERS.items() if c.kind == "bound"}
    assert bounds == {"computed-torque-oracle", "nmpc-oracle", "ideal-kinematic"}
    assert {n for n, c in CONTROLLERS.items() if not c.needs_dynamics} == {"ideal-kinematic"}
    assert all(c.kind in ("controller", "bound") and c.description for c in CONTROLLERS.values())
    assert get_controller("nn") is CONTROLLERS["nn"] and not get_controller("nn").is_bound
    with pytest.raises(UsageError, match="unknown controller 'pid'.*lqr-kinematic"):
        get_controller("pid")
    with pytest.raises(ValueError, match="kind must be one of controller, bound"):
        Controller("x", "an entry with a typo", "kinematic", kind="oracle")
    with pytest.raises(ValueError, match="family"):
        Controller("x", "an unknown law", "pid")


def test_registry_is_plain_data():
    """Importing the registry and the study plan costs no CasADi (the law imports it when built)."""
    import subprocess
    import sys

    code = ("import sys, toolbox.model.controllers, toolbox.studies.study; "
            "print(sorted(m for m in ('casadi', 'sympy', 'matplotlib', 'control') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_study_defaults_are_the_simulators():
    """The plan's option defaults (what a spec leaves out of its settings) are the simulator's own
    (one truth: a drift would silently relabel runs)."""
    import inspect

    from toolbox.sim.simulate import simulate
    from toolbox.studies.study import SIMULATE_DEFAULTS

    params = inspect.signature(simulate).parameters
    for name, value in SIMULATE_DEFAULTS.items():
        assert params[name].default == value, name


def test_scenarios_with_the_same_name_are_refused_before_any_run(tmp_path):
    """Two scenario files with the same name (here both `line`: the name key of a copy) would share
    figure names and report sections: refused at plan time naming both; a distinct name passes."""
    from toolbox.model.scenario import SCENARIO_DIR
    from toolbox.studies.study import study_plan

    text = (SCENARIO_DIR / "line.toml").read_text()
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a, b = tmp_path / "a" / "line.toml", tmp_path / "b" / "line.toml"
    a.write_text(text)
    b.write_text(text)
    with pytest.raises(UsageError) as exc:
        study_plan([str(a), str(b)], ["nn"], quick=True)
    msg = str(exc.value)
    assert str(a) in msg and str(b) in msg and "'line'" in msg
    with pytest.raises(UsageError, match="'line'"):
        study_plan(["line", str(a)], ["nn"], quick=True)
    renamed = tmp_path / "b" / "line_b.toml"
    renamed.write_text(text.replace('name = "line"', 'name = "line-b"') if 'name = "line"' in text
                       else 'name = "line-b"\n' + text)
    plan = study_plan([str(a), str(renamed)], ["nn"], quick=True)
    assert {s.scenario for s in plan} == {str(a), str(renamed)}
