"""Gain design: requested poles are achieved on the exact linearisation; bad input is refused."""
from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from toolbox.core.equivalence import json_equivalent
from toolbox.design import gains as gd
from toolbox.design import linearize as lz
from toolbox.errors import UsageError
from toolbox.studies import gain_study

PARAMS = {"m": 10.0, "I": 5.0, "R": 0.5, "r": 0.05, "d": 0.0}


def exact_kinematic_poles(design, d=0.0):
    """Eigenvalues of the *exact* (SymPy) linearised kinematic loop with the designed gains."""
    lin = lz.linearize("kinematic", v_r=design.v_r, omega_r=design.omega_r, gains=design.gains,
                       params={**PARAMS, "d": d})
    return np.sort_complex(np.linalg.eigvals(lin.A))


@pytest.mark.parametrize("v_r, omega_r, d, poles", [
    (0.5, 0.0, 0.0, [-1.0, -0.5 + 0.7j, -0.5 - 0.7j]),
    (0.5, 0.0, 0.0, [-2.0, -1.0, -1.5]),
    (1.0, 1.0, 0.0, [-1.2, -0.9 + 1.6j, -0.9 - 1.6j]),
    (0.8, -0.6, 0.1, [-1.0, -1.2 + 0.5j, -1.2 - 0.5j]),
])
def test_designed_gains_give_the_requested_poles(v_r, omega_r, d, poles):
    design = gd.design_kinematic_gains(v_r=v_r, omega_r=omega_r, d=d, poles=poles)
    assert min(design.gains.values()) > 0
    assert_allclose(exact_kinematic_poles(design, d), np.sort_complex(poles), rtol=1e-9, atol=1e-9)
    for k in design.candidates:  # every admissible candidate realises them too
        A = gd.kinematic_closed_loop(*k, v_r, omega_r, d)
        assert_allclose(np.sort_complex(np.linalg.eigvals(A)), np.sort_complex(poles), rtol=1e-9, atol=1e-9)
    if design.K_full is not None:  # control.place's unstructured gain places the same poles
        assert_allclose(np.sort_complex(design.full_poles), np.sort_complex(poles), rtol=1e-8, atol=1e-8)


def test_damping_specification():
    design = gd.design_kinematic_gains(v_r=0.5, zeta=0.8, omega_n=1.2, real_pole=-1.5)
    lin = lz.linearize("kinematic", v_r=0.5, gains=design.gains, params=PARAMS)
    rows = lin.damp()
    assert_allclose(sorted(r["zeta"] for r in rows), [0.8, 0.8, 1.0], rtol=1e-9)
    assert_allclose(sorted(r["wn"] for r in rows), [1.2, 1.2, 1.5], rtol=1e-9)
    # on a straight line (omega_r = 0): k1 = -real pole, w_n = v_r sqrt(k2), 2 zeta w_n = v_r k3
    assert design.k1 == pytest.approx(1.5)
    assert design.k2 == pytest.approx((1.2 / 0.5) ** 2)
    assert design.k3 == pytest.approx(2 * 0.8 * 1.2 / 0.5)


def test_block_place_equals_structured_solution_on_a_line():
    import control

    v_r = 0.7
    design = gd.design_kinematic_gains(v_r=v_r, poles=[-1.3, -0.6 + 0.9j, -0.6 - 0.9j])
    # e2, e3 block: edot = [[0, v_r], [0, 0]] e + [[0], [-1]] domega with domega = -F e
    F = np.asarray(control.place(np.array([[0.0, v_r], [0.0, 0.0]]), np.array([[0.0], [-1.0]]),
                                 [-0.6 + 0.9j, -0.6 - 0.9j]))
    assert_allclose(-F.ravel(), [design.k2 * v_r, design.k3 * v_r], rtol=1e-10)
    assert design.k1 == pytest.approx(1.3)


def test_closed_form_matches_exact_linearisation():
    for v_r, w_r, d in ((0.5, 0.0, 0.0), (1.0, 1.0, 0.2), (0.6, -0.4, -0.1)):
        lin = lz.linearize("error", v_r=v_r, omega_r=w_r, params={**PARAMS, "d": d})
        A0, B0 = gd.error_dynamics_matrices(v_r, w_r, d)
        assert_allclose(lin.A, A0, atol=1e-14)
        assert_allclose(lin.B, B0, atol=1e-14)
        kin = lz.linearize("kinematic", v_r=v_r, omega_r=w_r, gains={"k1": 1.1, "k2": 2.5, "k3": 1.7},
                           params={**PARAMS, "d": d})
        assert_allclose(kin.A, gd.kinematic_closed_loop(1.1, 2.5, 1.7, v_r, w_r, d), atol=1e-14)


def test_lqr_projection_is_exact_on_a_line():
    design = gd.design_kinematic_gains(v_r=0.5, method="lqr", Q=[1.0, 2.0, 1.0], R=[1.0, 0.5])
    assert design.projection_error < 1e-10
    assert_allclose(np.sort_complex(design.poles), np.sort_complex(design.full_poles), rtol=1e-9)
    assert design.k1 == pytest.approx(1.0)  # scalar e1 loop: k1 = sqrt(q1 / r1)
    turning = gd.design_kinematic_gains(v_r=1.0, omega_r=1.0, method="lqr")
    assert turning.projection_error > 1e-3 and max(p.real for p in turning.poles) < 0


def test_overrides_and_validity():
    design = gd.design_kinematic_gains(v_r=1.0, omega_r=1.0, poles=[-1.2, -0.9 + 1.6j, -0.9 - 1.6j])
    ov = design.overrides()
    assert set(ov) == {"gains.k1", "gains.k2", "gains.k3"}
    assert "v_r > 0" in design.validity
    from toolbox.model.scenario import load_scenario

    sc = load_scenario("circle").with_overrides(ov)
    assert sc.gains.k2 == pytest.approx(design.k2)
    lqr = gd.lqr_kinematic_overrides("line")
    assert set(lqr) == {"gains.k1", "gains.k2", "gains.k3"} and min(lqr.values()) > 0


def test_velocity_gain_from_bandwidth():
    vd = gd.design_velocity_gain([1.8, 3.6], params=PARAMS)
    assert_allclose(vd.K4, [18.0, 18.0], rtol=1e-12)  # the paper's K4 is bandwidths 1.8 and 3.6 rad/s
    lin = lz.linearize("closed", v_r=1.0, gains={"k1": 1, "k2": 3, "k3": 2, "K4": list(vd.K4)}, params=PARAMS)
    assert_allclose(np.diag(lin.A)[3:], [-1.8, -3.6], rtol=1e-12)
    smooth = gd.design_velocity_gain(5.0, params=PARAMS, kd=[1.0, 1.0], epsilon=0.1)
    lin = lz.linearize("closed", v_r=1.0, gains={"k1": 1, "k2": 3, "k3": 2, "K4": list(smooth.K4),
                                                 "kd": [1.0, 1.0]}, params=PARAMS, robust="tanh", epsilon=0.1)
    assert_allclose(np.diag(lin.A)[3:], [-5.0, -5.0], rtol=1e-12)
    assert_allclose(gd.design_velocity_gain(2.0, Mbar=[[4.0, 0.0], [0.0, 2.0]]).K4, [8.0, 4.0])


@pytest.mark.parametrize("kwargs, words", [
    (dict(v_r=0.0, poles=[-1, -2, -3]), ["v_r must be > 0"]),
    (dict(v_r=-1.0, poles=[-1, -1 + 1j, -2 + 1j]), ["v_r must be > 0", "conjugate pairs"]),
    (dict(v_r=1.0, poles=[-1, 2, -3]), ["negative real parts"]),
    (dict(v_r=1.0, poles=[-1, -2]), ["exactly 3 poles"]),
    (dict(v_r=1.0, poles=[-1, -2, -3], zeta=0.7, omega_n=1.0), ["not both"]),
    (dict(v_r=1.0, zeta=-0.7, omega_n=0.0), ["zeta must be", "omega_n must be"]),
    (dict(v_r=1.0, method="lqr", R=[[1.0, 0.0], [0.0, 0.0]], Q=np.ones((2, 2))), ["R must be positive definite",
                                                                                 "Q must be a finite 3x3"]),
    (dict(v_r=1.0, method="pid"), ["unknown method"]),
])
def test_bad_input_is_reported(kwargs, words):
    with pytest.raises(UsageError) as exc:
        gd.design_kinematic_gains(**kwargs)
    for word in words:
        assert word in str(exc.value)


def test_unrealisable_poles_name_the_solutions():
    # on a circle the turn rate couples e1 and e2: this well-damped set needs k1 < 0
    with pytest.raises(ValueError, match="cannot realise.*k1 = -"):
        gd.design_kinematic_gains(v_r=1.0, omega_r=1.0, zeta=0.7071, omega_n=1.5)
    # s^3 + a2 s^2 + a1 s + a0 with a1 < omega_r^2 forces k2 <= 0 for every real root
    with pytest.raises(ValueError, match="cannot realise"):
        gd.design_kinematic_gains(v_r=1.0, omega_r=2.0, poles=[-0.2, -0.3, -0.4])


def test_velocity_bad_input():
    with pytest.raises(UsageError) as exc:
        gd.design_velocity_gain(-1.0, kd=[1.0, 1.0])
    for word in ("bandwidth must be", "exactly one of Mbar or params", "kd and epsilon go together"):
        assert word in str(exc.value)
    with pytest.raises(ValueError, match="below what the tanh robust term"):
        gd.design_velocity_gain(1.0, Mbar=np.diag([10.0, 5.0]), kd=[1.0, 1.0], epsilon=0.01)


def test_gains_study_runs_and_renders():
    from toolbox.cli.linearize import render_gains

    study = gain_study.run_gains_study(scenarios=("circle",), robust=("tanh",), horizon=1.0)
    labels = [r["gains"] for r in study["rows"]]
    assert labels == ["paper", "place", "lqr", "place+K4"]
    assert all(r["status"] == "ok" for r in study["rows"])
    by = {r["gains"]: r for r in study["rows"]}
    assert by["paper"]["k"] == [1.0, 3.0, 2.0]
    assert_allclose(by["place+K4"]["K4"], [60.0, 30.0], rtol=1e-12)  # 3 x 2 rad/s x diag(10, 5)
    # the designed kinematic poles are those of the linearised closed loop's posture block
    assert by["place"]["linearized"]["closed/none"]["max_real"] < by["paper"]["linearized"]["closed/none"]["max_real"]
    text = render_gains(study)
    assert "## circle" in text and "| place+K4 | tanh |" in text


def test_study_gain_sets_reproduce_the_committed_designs():
    """The closed-form designs of the gain study (no simulation) are the committed ones in
    reports/control/gains.json, number for number (the split of design and study kept them)."""
    import json
    from pathlib import Path

    committed = json.loads((Path(__file__).resolve().parent.parent / "reports" / "control" / "gains.json").read_text())
    for name, designs in committed["designs"].items():
        fresh = {k: v["design"] for k, v in gain_study.study_gain_sets(name).items()}
        # the committed file is regenerated on any CPU: equal under the output writer's rule (1e-8)
        assert json_equivalent(json.loads(json.dumps(fresh)), designs), name
        assert list(gd.operating_point(gain_study._scenario(name))) == committed["operating_points"][name]
    assert committed["spec"]["place"] == gain_study.STUDY_PLACE


def test_design_module_runs_no_simulation():
    """design/gains.py is closed forms only: the simulated study lives in studies/gain_study.py."""
    assert not hasattr(gd, "run_gains_study") and not hasattr(gd, "study_gain_sets")


def _plain(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, complex):
        return [obj.real, obj.imag]
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(type(obj).__name__)


@pytest.mark.slow
def test_gains_study_reproduces_the_committed_report_exactly():
    """The whole simulated gain study (24 runs, ~5 s warm) against reports/control/gains.json:
    every number identical (the JSON texts compare equal)."""
    import json
    from pathlib import Path

    committed = json.loads((Path(__file__).resolve().parent.parent / "reports" / "control" / "gains.json").read_text())
    fresh = json.loads(json.dumps(gain_study.run_gains_study(epsilon=committed["epsilon"]), default=_plain))
    assert len(fresh["rows"]) == len(committed["rows"]) == 24
    for a, b in zip(fresh["rows"], committed["rows"]):
        assert json_equivalent(a, b), (a["scenario"], a["gains"], a["robust"])
    assert json_equivalent(fresh, committed)
