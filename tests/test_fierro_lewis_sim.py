"""The ``fierro-lewis`` controller in the simulator (issue 12): the generated law against the
NumPy reference (toolbox.analysis.reference_fierro_lewis), a closed loop against an
independent NumPy RK4 loop (reference law, hand-written plant and Kanayama command), the
scenario settings and their errors, the CLI, and the two engines bit for bit.

Independent routes: the law of the reference is plain NumPy written from the paper's
equations; the loop below writes the paper model's reduced dynamics (d = 0), the wheel map
B̄⁻¹, Kanayama's v_c and its closed-form rate by hand, so only the reference law is shared
with (a)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from tests.conftest import examples
from toolbox.analysis import reference_fierro_lewis as ref
from toolbox.codegen import functions as F
from toolbox.codegen.cache import compiler_available
from toolbox.errors import UsageError
from toolbox.model import fierro_lewis as FLS
from toolbox.model.scenario import ScenarioError, load_scenario
from toolbox.sim.simulate import simulate, simulate_batch

N_H = 3  # small: a fast build; the default n_h = 10 runs in the CLI test


# --------------------------------------------------------------------------- helpers

def _wheels_inverse(taubar, R, r):
    """B̄⁻¹ of the paper/com models: tau_bar = (1/r) [[1, 1], [R, -R]] [tau_r, tau_l]."""
    return np.array([r / 2 * (taubar[0] + taubar[1] / R), r / 2 * (taubar[0] - taubar[1] / R)])


def _ref_params(gains, fls: FLS.FierroLewisSettings, d):
    return {"K4": np.asarray(gains[3:5]), "K_Z": fls.K_Z, "Z_B": fls.Z_B, "kappa_e": fls.kappa_e,
            "F": fls.diagonal("F"), "G": fls.diagonal("G"), "kappa": fls.kappa, "k1": gains[0], "k2": gains[1],
            "d": d}


# --------------------------------------------------------------------------- (0) settings


def test_toolbox_defaults_equal_the_derivations():
    """The toolbox copies the derivation's DEFAULTS (it must not import SymPy at run time)."""
    from derivation.fierro_lewis import DEFAULTS, N_IN

    assert FLS.N_IN == N_IN == ref.N_IN
    assert FLS.DEFAULTS == {k: v for k, v in DEFAULTS.items() if k != "K4"}
    # K4 is the scenario's gains.K4: the derivation's choice is the built-in scenarios' value
    for name in ("line", "circle", "ellipse"):
        assert tuple(load_scenario(name).gains.K4) == tuple(DEFAULTS["K4"])


def test_initial_weights_are_the_references():
    fls = FLS.FierroLewisSettings(n_h=4, W0=0.25, V0_scale=0.5, V0_seed=7)
    W, V = ref.fl_initial_weights(4, W0=0.25, V0_scale=0.5, V0_seed=7)
    assert_array_equal(fls.initial_weights(), ref.pack_weights(W, V))
    assert fls.n_weights == 36 == FLS.n_weights(4)
    assert FLS.hidden_size(36) == 4


def test_scenario_table_defaults_and_overrides():
    sc = load_scenario("line")
    assert sc.fierro_lewis is None and "fierro_lewis" not in sc.to_dict()  # other scenarios unchanged
    o = sc.with_overrides({"fierro_lewis.F": 5.0, "fierro_lewis.n_h": 4, "fierro_lewis.G": [1, 2, 3, 4, 5, 6, 7]})
    assert o.fierro_lewis.F == 5.0 and o.fierro_lewis.n_h == 4 and o.fierro_lewis.kappa_e == FLS.DEFAULTS["kappa_e"]
    assert_array_equal(o.fierro_lewis.settings_vector(),
                       [0.1, 10.0, 0.1, 0.0, 5, 5, 5, 5, 1, 2, 3, 4, 5, 6, 7])
    back = type(o).__module__  # round trip through to_dict
    from toolbox.model.scenario import scenario_from_dict

    assert scenario_from_dict(o.to_dict()) == o, back


def test_bad_settings_name_each_problem():
    sc = load_scenario("line")
    bad = {"fierro_lewis.n_h": 0, "fierro_lewis.F": -1.0, "fierro_lewis.G": [1.0, 2.0], "fierro_lewis.kappa": 2,
           "fierro_lewis.K_Z": "big", "fierro_lewis.V0_seed": 1.5, "fierro_lewis.bogus": 1}
    with pytest.raises(ScenarioError) as exc:
        sc.with_overrides(bad)
    text = "\n".join(exc.value.problems)
    for key in ("fierro_lewis.n_h", "fierro_lewis.G", "fierro_lewis.kappa", "fierro_lewis.K_Z",
                "fierro_lewis.V0_seed", "fierro_lewis.bogus"):
        assert key in text, (key, text)
    assert "fierro_lewis.F must be > 0" in text or "fierro_lewis.F" in text
    with pytest.raises(ScenarioError, match="fierro_lewis.F has 2 entries"):
        sc.with_overrides({"fierro_lewis.n_h": 3, "fierro_lewis.F": [1.0, 2.0]})
    with pytest.raises(ScenarioError, match="fierro_lewis must be a table"):
        sc.with_overrides({"fierro_lewis": 3})
    # the simulator's own options that do not fit
    with pytest.raises(UsageError) as exc:
        simulate(scenario="line", controller="fierro-lewis", gamma=[1.0], W0=[1.0, 2.0])
    text = "\n".join(exc.value.problems)
    assert "gamma does not apply" in text and "W0 has 2 entries" in text and "90 weights" in text


_HOSTILE = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=True),
                    st.text(max_size=5), st.lists(st.floats(allow_nan=True), max_size=12),
                    st.lists(st.lists(st.integers(), max_size=2), max_size=2),
                    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


@settings(max_examples=examples(200), deadline=None)
@given(values=st.dictionaries(st.sampled_from([*FLS.KEYS, "bogus"]), _HOSTILE, min_size=1, max_size=4))
def test_hostile_settings_are_accepted_or_named(values):
    """Any values: a valid scenario whose settings are those values, or a ScenarioError whose
    problems name every key that was refused (never another exception)."""
    sc = load_scenario("line")
    try:
        out = sc.with_overrides({f"fierro_lewis.{k}": v for k, v in values.items()})
    except ScenarioError as exc:
        text = "\n".join(exc.problems)
        assert all(p.startswith(("fierro_lewis.", "unknown key fierro_lewis.")) for p in exc.problems), text
        return
    fls = out.fierro_lewis
    for k, v in values.items():
        if v is not None:  # None removes the key: its default
            got = getattr(fls, k)
            assert (list(got) if isinstance(got, tuple) else [got]) == (list(v) if isinstance(v, list) else [v])
    assert fls.settings_vector().shape == (FLS.n_settings(fls.n_h),)


# --------------------------------------------------------------------------- (a) the law


@pytest.mark.parametrize("model", ["paper", "com"])
def test_generated_law_matches_the_numpy_reference(model):
    info = F.model_info(model)
    fn = F.compiled(model, F.fierro_lewis_purpose(N_H)) if compiler_available() else \
        F.symbolic(model, F.fierro_lewis_purpose(N_H))
    assert fn.name_in() == ["q", "nu", "W", "ref", "gains", "settings", "params"]
    assert fn.name_out() == ["tau", "Wdot", "vc", "ec"]
    trk = F.symbolic(model, "tracking")
    rng = np.random.default_rng(12)
    checked = 0
    for i in range(20):
        q = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi)])
        nu = rng.uniform(-1, 1, 2)
        r = np.array([*rng.uniform(-2, 2, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0.2, 1.5),
                      *rng.uniform(-1, 1, 3)])
        gains = np.concatenate([rng.uniform(0.5, 5, 5), rng.uniform(0, 2, 2), np.ones(info.n_weights)])
        par = {"m": rng.uniform(5, 15), "I": rng.uniform(3, 8), "d": rng.uniform(-0.2, 0.2),
               "R": rng.uniform(0.3, 0.6), "r": rng.uniform(0.03, 0.08)}
        if model == "paper" and i % 2 == 0:
            par["d"] = 0.0
        p = np.array([par[n] for n in info.parameters])
        fls = FLS.FierroLewisSettings(n_h=N_H, F=tuple(rng.uniform(1, 20, N_H)), G=tuple(rng.uniform(1, 20, 7)),
                                      kappa_e=rng.uniform(0.01, 1), K_Z=rng.uniform(0.01, 1), Z_B=rng.uniform(1, 10),
                                      kappa=float(i % 2))
        W, V = rng.normal(0, 1, (N_H, 2)), rng.normal(0, 1, (ref.N_IN, N_H))
        out = fn(q=q, nu=nu, W=ref.pack_weights(W, V), ref=r, gains=gains, settings=fls.settings_vector(), params=p)
        t = trk(q=q, nu=nu, ref=r, gains=gains, params=p)
        e, vc, vcd = (np.asarray(t[k]).ravel() for k in ("e", "vc", "vc_dot"))
        ec = vc - nu
        prm = _ref_params(gains, fls, par["d"])
        taubar = ref.fl_control(ec, vc, vcd, nu, W, V, prm, e=e)
        Wd, Vd = ref.fl_tuning(ec, vc, vcd, nu, W, V, prm)
        assert_allclose(np.asarray(out["tau"]).ravel(), _wheels_inverse(taubar, par["R"], par["r"]),
                        rtol=1e-10, atol=1e-12)
        assert_allclose(np.asarray(out["Wdot"]).ravel(), ref.pack_weights(Wd, Vd), rtol=1e-10, atol=1e-12)
        assert_allclose(np.asarray(out["vc"]).ravel(), vc, rtol=0, atol=0)
        assert_allclose(np.asarray(out["ec"]).ravel(), ec, rtol=1e-12, atol=1e-14)
        checked += 1
    assert checked == 20


@pytest.mark.slow  # derives the paper model and the Fierro & Lewis stage (SymPy, ~2 s)
def test_structured_form_is_proved_and_the_proof_can_fail():
    """The generator's structured law (shared intermediates) is used only when SymPy proves it
    equal to the derivation's; a derivation with one sign flipped is not matched."""
    import dataclasses

    import sympy as sp

    from derivation import fierro_lewis as FLd
    from derivation import symbols as S

    fl = F._fierro_lewis("paper", 2)
    assert F._fierro_lewis_structured(fl) is not None
    e_c, norm_ec = sp.Matrix(S.e_c), sp.sqrt(S.e4**2 + S.e5**2)
    flipped = FLd.tuning_laws(fl.sigma, fl.sigma_prime, fl.x, e_c, fl.W, fl.V, fl.F, fl.G, norm_ec, {"W_emod": +1})
    assert not (flipped[0] - fl.W_dot).is_zero_matrix  # the flip changes the derivation's law
    bad = dataclasses.replace(fl, W_dot=flipped[0])
    assert F._fierro_lewis_structured(bad) is None


def test_the_law_comparison_can_fail():
    """A flipped sign of the e-modification term of the reference is seen (rtol 1e-10)."""
    fn = F.symbolic("paper", F.fierro_lewis_purpose(N_H))
    info = F.model_info("paper")
    rng = np.random.default_rng(3)
    W, V = rng.normal(0, 1, (N_H, 2)), rng.normal(0, 1, (ref.N_IN, N_H))
    q, nu = np.array([0.3, -0.2, 0.4]), np.array([0.2, -0.1])
    r = np.array([1.0, 0.5, 0.2, 0.8, 0.1, 0.05, -0.02])
    gains = np.array([1.0, 3.0, 2.0, 18.0, 18.0, 1.0, 1.0, *np.ones(info.n_weights)])
    p = np.array([10.0, 5.0, 0.0, 0.5, 0.05])
    fls = FLS.FierroLewisSettings(n_h=N_H)
    out = np.asarray(fn(q=q, nu=nu, W=ref.pack_weights(W, V), ref=r, gains=gains, settings=fls.settings_vector(),
                        params=p)["Wdot"]).ravel()
    vc = np.asarray(F.symbolic("paper", "tracking")(q=q, nu=nu, ref=r, gains=gains, params=p)["vc"]).ravel()
    vcd = np.asarray(F.symbolic("paper", "tracking")(q=q, nu=nu, ref=r, gains=gains, params=p)["vc_dot"]).ravel()
    prm = _ref_params(gains, fls, 0.0)
    flipped = dict(prm, kappa_e=-prm["kappa_e"])
    Wd, Vd = ref.fl_tuning(vc - nu, vc, vcd, nu, W, V, flipped)
    assert not np.allclose(out, ref.pack_weights(Wd, Vd), rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------- (b) closed loop


class _NumpyLoop:
    """RK4 of the paper model (d = 0) under the reference law, written independently of the
    generated code: Kanayama's v_c and its rate, the reduced dynamics, B̄⁻¹, Coulomb friction
    f sgn(nu), the simulator's conventions (continuous: the law at every RK4 stage with the
    reference at t, t + dt/2, t + dt; hold: the law at the step start, Wdot held)."""

    def __init__(self, scn, fls: FLS.FierroLewisSettings):
        self.scn, self.fls = scn, fls
        g, P = scn.gains, scn.params
        assert P.d == 0.0
        self.k1, self.k2, self.k3 = g.k1, g.k2, g.k3
        self.prm = _ref_params([g.k1, g.k2, g.k3, *g.K4], fls, 0.0)
        self.m, self.I, self.R, self.r = P.m, P.I, P.R, P.r
        fr = scn.friction
        self.f = np.array([fr.f1, fr.f2])
        self.n_h = fls.n_h

    def law(self, x, z, rf):
        X, Y, th, v, w = x
        xr, yr, thr, vr, wr, vdr, wdr = rf
        c, s = math.cos(th), math.sin(th)
        e1 = c * (xr - X) + s * (yr - Y)
        e2 = -s * (xr - X) + c * (yr - Y)
        e3 = thr - th
        k1, k2, k3 = self.k1, self.k2, self.k3
        vc = np.array([vr * math.cos(e3) + k1 * e1, wr + k2 * vr * e2 + k3 * vr * math.sin(e3)])
        e1d, e2d, e3d = w * e2 - v + vr * math.cos(e3), -w * e1 + vr * math.sin(e3), wr - w
        vcd = np.array([vdr * math.cos(e3) - vr * math.sin(e3) * e3d + k1 * e1d,
                        wdr + k2 * (vdr * e2 + vr * e2d) + k3 * (vdr * math.sin(e3) + vr * math.cos(e3) * e3d)])
        nu = np.array([v, w])
        W, V = ref.unpack_weights(z, self.n_h)
        ec = vc - nu
        taubar = ref.fl_control(ec, vc, vcd, nu, W, V, self.prm, e=(e1, e2, e3))
        Wd, Vd = ref.fl_tuning(ec, vc, vcd, nu, W, V, self.prm)
        return _wheels_inverse(taubar, self.R, self.r), ref.pack_weights(Wd, Vd)

    def plant(self, x, tau, levels):
        X, Y, th, v, w = x
        taud = levels * np.sign([v, w])
        tr, tl = tau
        return np.array([v * math.cos(th), v * math.sin(th), w,
                         ((tr + tl) / self.r - taud[0]) / self.m, (self.R * (tr - tl) / self.r - taud[1]) / self.I])

    def run(self, hold_every: int = 0) -> np.ndarray:
        scn = self.scn
        N, h = scn.n_steps, scn.dt
        t = np.arange(N + 1) * h
        r0, rh, r1 = (scn.reference.sample(t + a) for a in (0.0, h / 2, h))
        i = scn.initial
        x = np.array([i.x, i.y, i.theta, i.v, i.omega])
        z = self.fls.initial_weights()
        out = np.empty((N + 1, 5 + z.size))
        out[0] = np.concatenate([x, z])
        step = scn.friction.step
        for k in range(N):
            levels = self.f + (step.value if step is not None and k >= scn.step_index(step.time) else 0.0)
            if hold_every:
                if k % hold_every == 0:
                    u, zd = self.law(x, z, r0[k])
                k1 = self.plant(x, u, levels)
                k2 = self.plant(x + h / 2 * k1, u, levels)
                k3 = self.plant(x + h / 2 * k2, u, levels)
                k4 = self.plant(x + h * k3, u, levels)
                z = z + h * zd
            else:
                u1, w1 = self.law(x, z, r0[k])
                k1 = self.plant(x, u1, levels)
                u2, w2 = self.law(x + h / 2 * k1, z + h / 2 * w1, rh[k])
                k2 = self.plant(x + h / 2 * k1, u2, levels)
                u3, w3 = self.law(x + h / 2 * k2, z + h / 2 * w2, rh[k])
                k3 = self.plant(x + h / 2 * k2, u3, levels)
                u4, w4 = self.law(x + h * k3, z + h * w3, r1[k])
                k4 = self.plant(x + h * k3, u4, levels)
                z = z + h / 6 * (w1 + 2 * w2 + 2 * w3 + w4)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            out[k + 1] = np.concatenate([x, z])
        return out


# 300 steps; the friction step moved inside the horizon; kappa = 1 exercises c_kin
LOOP = {"T": 0.3, "friction.step.time": 0.15, "fierro_lewis.n_h": N_H, "fierro_lewis.kappa": 1.0,
        "fierro_lewis.F": 20.0, "fierro_lewis.V0_seed": 5}


@pytest.mark.parametrize("period", [None, 0.005])
def test_closed_loop_matches_an_independent_numpy_rk4(period):
    scn = load_scenario("line").with_overrides(LOOP)
    res = simulate(scenario=scn, controller="fierro-lewis", control_period=period, lyapunov=False)
    assert res.success and res.W.shape == (301, FLS.n_weights(N_H))
    X = _NumpyLoop(scn, scn.fierro_lewis).run(0 if period is None else 5)
    got = np.column_stack([res.q, res.nu, res.W])
    assert_allclose(got, X, rtol=1e-9, atol=1e-11)
    assert np.abs(X[-1, 5:] - X[0, 5:]).max() > 1e-4  # the weights did learn (not a vacuous comparison)


def test_reduced_and_full_plant_agree_with_noise():
    over = {**LOOP, "T": 0.5, "noise": {"std_pose": 1e-3, "std_velocity": 1e-3, "seed": 2}}
    red = simulate(scenario="line", controller="fierro-lewis", overrides=over)
    full = simulate(scenario="line", controller="fierro-lewis", overrides=over, plant="full")
    assert red.success and full.success and "_noise" in red.settings["step_function"]
    assert_allclose(full.q, red.q, atol=1e-8)
    assert_allclose(full.W, red.W, atol=1e-8)
    quiet = simulate(scenario="line", controller="fierro-lewis", overrides=LOOP | {"T": 0.5})
    assert np.abs(quiet.W - red.W).max() > 1e-6  # the controller does see the noise


def test_settings_are_recorded_and_batch_runs_match_single_runs():
    base = {**LOOP, "T": 0.2}
    runs = simulate_batch(scenario="line", controller="fierro-lewis", overrides=base,
                          variations=[{}, {"fierro_lewis.F": 2.0}, {"initial.x": 1.8}])
    for var, res in zip([{}, {"fierro_lewis.F": 2.0}, {"initial.x": 1.8}], runs):
        single = simulate(scenario="line", controller="fierro-lewis", overrides={**base, **var})
        assert_array_equal(res.W, single.W)
        assert_array_equal(res.q, single.q)
    st = runs[1].settings
    assert st["controller_settings"]["F"] == 2.0 and st["controller_settings"]["n_h"] == N_H
    assert st["gamma"] == [] and len(st["W0"]) == FLS.n_weights(N_H)
    assert "_h3_" in st["step_function"]
    with pytest.raises(UsageError, match="changes what the runs share"):  # n_h is structural: one plan per batch
        simulate_batch(scenario="line", controller="fierro-lewis", overrides=base,
                       variations=[{}, {"fierro_lewis.n_h": 2}])


# --------------------------------------------------------------------------- (c) CLI


def _run(argv, capsys):
    from toolbox.__main__ import main

    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.slow  # the default n_h = 10 (a ~7500-instruction step; compiled once per cache)
def test_cli_simulate_with_the_defaults(tmp_path, capsys):
    code, out, err = _run(["simulate", "--scenario", "line", "--controller", "fierro-lewis", "--out", tmp_path],
                          capsys)
    assert code == 0, err
    doc = json.loads((tmp_path / "metrics.json").read_text())
    assert doc["controller"] == "fierro-lewis"
    assert doc["settings"]["controller_settings"] == FLS.FierroLewisSettings().to_table()
    assert doc["metrics"]["final_position_error"] < 0.05


def test_cli_set_and_bad_settings(tmp_path, capsys):
    code, _, err = _run(["simulate", "--scenario", "line", "--controller", "fierro-lewis", "--set", "T=0.2",
                         "--set", "friction=null", "--set", "fierro_lewis.n_h=3", "--set", "fierro_lewis.F=2.5",
                         "--out", tmp_path], capsys)
    assert code == 0, err
    doc = json.loads((tmp_path / "metrics.json").read_text())
    assert doc["settings"]["controller_settings"]["F"] == 2.5
    code, _, err = _run(["simulate", "--scenario", "line", "--controller", "fierro-lewis",
                         "--set", "fierro_lewis.n_h=0", "--set", "fierro_lewis.Z_B=-1",
                         "--set", "fierro_lewis.nope=1"], capsys)
    assert code == 2
    for key in ("fierro_lewis.n_h", "fierro_lewis.Z_B", "fierro_lewis.nope"):
        assert key in err, (key, err)


@pytest.mark.skipif(not compiler_available(), reason="needs gcc")
def test_cli_codegen_exports_the_law(tmp_path, capsys):
    import subprocess

    code, out, err = _run(["codegen", "--controller", "fierro-lewis", "--n-h", N_H, "--out", tmp_path], capsys)
    assert code == 0, err
    readme = (tmp_path / "README.txt").read_text()
    assert "settings" in readme and f"{FLS.n_weights(N_H)} weights" in readme
    subprocess.run(["gcc", "-c", "-o", str(tmp_path / "law.o"), str(tmp_path / "paper_fierro_lewis_law.c")],
                   check=True)
    code, _, err = _run(["codegen", "--controller", "nn", "--n-h", 3, "--out", tmp_path / "x"], capsys)
    assert code == 2 and "--n-h applies to controller fierro-lewis only" in err


# --------------------------------------------------------------------------- (d) engines


@pytest.mark.skipif(not compiler_available(), reason="the C engine needs gcc")
@pytest.mark.parametrize("period", [None, 0.005])
def test_engines_agree_bit_for_bit(period):
    over = {**LOOP, "T": 1.2, "noise": {"std_pose": 1e-3, "std_velocity": 1e-3, "seed": 4}}  # two casadi blocks
    a = simulate(scenario="line", controller="fierro-lewis", overrides=over, control_period=period, engine="c")
    b = simulate(scenario="line", controller="fierro-lewis", overrides=over, control_period=period,
                 engine="casadi")
    assert a.settings["engine"] == "c" and b.settings["engine"] == "casadi"
    for name in ("t", "q", "nu", "W", "tau", "vc"):
        assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name, strict=True)


@pytest.mark.skipif(not compiler_available(), reason="the compiled metrics engines need gcc")
def test_streaming_metrics_engines_agree_with_the_reference():
    """simulate_metrics (the campaign engine) is generic over controllers: its compiled scalar and
    lane drivers give the metrics of simulate_batch + compute_metrics."""
    from toolbox.analysis.streaming import simulate_metrics

    over = {**LOOP, "T": 0.4}
    var = [{"initial.x": 2.0 + 0.1 * i} for i in range(3)]
    got = {eng: simulate_metrics(scenario="line", controller="fierro-lewis", variations=var, overrides=over,
                                 metrics_engine=eng) for eng in ("reference", "scalar", "lanes")}
    assert np.isfinite(got["reference"]["final_position_error"]).all()
    assert np.isnan(got["reference"]["diverged_at"]).all()
    for name, a in got["reference"].items():
        for eng in ("scalar", "lanes"):
            assert_allclose(got[eng][name], a, rtol=1e-12, atol=1e-14, err_msg=f"{eng}: {name}")


def test_a_warm_run_imports_no_sympy():
    """The warm path (every function in the cache: the test above built them) imports neither
    SymPy nor the derivation."""
    import subprocess
    import sys

    code = ("import sys; from toolbox.sim.simulate import simulate; "
            f"r = simulate(scenario='line', controller='fierro-lewis', overrides={LOOP!r}); "
            "print(r.success, sorted(m for m in sys.modules if m.split('.')[0] in ('sympy', 'derivation')))")
    simulate(scenario="line", controller="fierro-lewis", overrides=LOOP)  # warm in this cache
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "True []", out
