"""Certificates of L_dot <= 0 (toolbox.analysis.certify) and their independent checker."""
from __future__ import annotations

import copy
import hashlib
from fractions import Fraction

import pytest

pytest.importorskip("flint")
import sympy as sp  # noqa: E402

from toolbox.analysis.certificate_check import CertificateError, check_certificate  # noqa: E402
from toolbox.analysis.certify import (Certifier, Problem, certificate_document,  # noqa: E402
                                      certify_condition, condition_problem)


# --------------------------------------------------------------------------- a known answer in 2-D


def _disc_problem():
    x, y = sp.symbols("x y", real=True)
    f = 1 - x**2 - y**2  # > 0 exactly inside the open unit disc
    return Problem(names=("x", "y"), variables=(x, y), lo=(Fraction(-2), Fraction(-2)),
                   hi=(Fraction(2), Fraction(2)), f=f, squares=sp.Integer(0), alpha=Fraction(0), label="disc")


def _dist2_range(lo, hi):
    """Exact min and max of x^2 + y^2 over a box."""
    mins = sum((Fraction(0) if a <= 0 <= b else min(a * a, b * b)) for a, b in zip(lo, hi))
    maxs = sum(max(a * a, b * b) for a, b in zip(lo, hi))
    return mins, maxs


def _leaf_boxes(doc):
    lo = [Fraction(a) for a, _ in doc["box"]]
    hi = [Fraction(b) for _, b in doc["box"]]
    stack = [(doc["tree"], lo, hi)]
    while stack:
        node, lo, hi = stack.pop()
        if "split" in node:
            j, x = node["split"][0], Fraction(node["split"][1])
            a_hi, b_lo = list(hi), list(lo)
            a_hi[j], b_lo[j] = x, x
            stack += [(node["children"][0], lo, a_hi), (node["children"][1], b_lo, hi)]
        else:
            yield node, lo, hi


def test_disc_certificate_covers_exactly_the_complement_of_the_disc():
    res = Certifier(_disc_problem()).run(3000, exhaustive=True)
    doc = certificate_document(res)
    vol = {"certified": Fraction(0), "positive": Fraction(0)}
    for leaf, lo, hi in _leaf_boxes(doc):
        dmin, dmax = _dist2_range(lo, hi)
        if leaf["status"] == "certified":  # f <= 0 on the whole box: the box is outside the open disc
            assert dmin >= 1, (lo, hi)
        elif leaf["status"] == "positive":  # f > 0 on the whole box: inside the open disc
            assert dmax < 1, (lo, hi)
        elif leaf["status"] == "refuted":
            z = [Fraction(t) for t in leaf["point"]]
            assert z[0] ** 2 + z[1] ** 2 < 1
        else:
            assert leaf["status"] == "undecided"
        if leaf["status"] in vol:
            vol[leaf["status"]] += (hi[0] - lo[0]) * (hi[1] - lo[1]) / 16
    # the known answer: area fraction pi/16 inside, 1 - pi/16 outside; the undecided rim is thin
    import math
    assert 1 - math.pi / 16 - 0.02 < float(vol["certified"]) <= 1 - math.pi / 16
    assert math.pi / 16 - 0.03 < float(vol["positive"]) <= math.pi / 16
    assert res.verdict == "refuted"
    assert check_certificate(doc)["verdict"] == "refuted"


def test_disc_without_the_disc_is_certified():
    p = _disc_problem()
    p.lo = (Fraction(1), Fraction(-2))  # x >= 1: outside the disc (f = 0 at (1, 0) only)
    res = Certifier(p).run(500)
    assert res.verdict == "certified"
    assert check_certificate(certificate_document(res))["verdict"] == "certified"


# --------------------------------------------------------------------------- the paper's conditions


@pytest.fixture(scope="module")
def setting():
    from toolbox.analysis.lyapunov import lyapunov_functions
    from toolbox.analysis.region import Region
    from toolbox.analysis.verify import default_conditions
    from toolbox.model.scenario import load_scenario

    fns = lyapunov_functions("paper")
    sc = load_scenario("line")
    conds = {c.label: c for c in default_conditions(0.05, min(sc.gains.kd))}
    return fns, sc, Region(kd=sc.gains.kd), conds


def test_derived_law_d0_is_certified_like_the_symbolic_proof(setting):
    fns, sc, base, conds = setting
    cond = conds["derived law, d = 0"]
    res = certify_condition(fns, cond, base, sc, budget=600)
    assert res.verdict == "certified", res.counts
    assert res.volumes["certified"] == 1
    out = check_certificate(certificate_document(res))
    assert out["verdict"] == "certified" and out["leaves"]["undecided"] == 0
    # the claim is L_dot <= -alpha (e1^2 + e4^2 + e5^2 + sin(e3)^2) with the stated alpha
    e1, e3, e4, e5 = sp.symbols("e1 e3 e4 e5", real=True)
    assert sp.expand(res.problem.squares - (e1**2 + e4**2 + e5**2 + sp.sin(e3)**2)) == 0
    assert res.problem.alpha > 0


def _independent_ldot(setting, cond, point):
    """L_dot at the point by SymPy at exact rationals (the derivation's expression, own substitution)
    and by the generated CasADi function."""
    import numpy as np

    from toolbox.analysis.verify import _params_with_d

    fns, sc, base, conds = setting
    prob = condition_problem(fns, cond, base, sc)
    z = [Fraction(t) for t in point]
    exact = prob.f.xreplace({v: sp.Rational(q.numerator, q.denominator) for v, q in zip(prob.variables, z)})
    zf = np.array([float(q) for q in z])
    c = fns.constants(fns.gains_vector(sc.gains), _params_with_d(fns, sc, cond.d), cond.switches())
    return float(sp.N(exact, 30)), float(fns.at_point(zf, c)["L_dot"])


@pytest.mark.parametrize("label, budget", [pytest.param("printed law (38), d = 0", 20, marks=pytest.mark.slow),
                                           ("derived law, d = 0.1", 400)])
def test_refuted_conditions_give_counterexamples_with_positive_L_dot(setting, label, budget):
    fns, sc, base, conds = setting
    cond = conds[label]
    res = certify_condition(fns, cond, base, sc, budget=budget)
    assert res.verdict == "refuted"
    cx = res.counterexample
    lower = Fraction(cx["lower"])
    assert lower > 0
    exact, generated = _independent_ldot(setting, cond, cx["point"])
    assert exact >= float(lower) * (1 - 1e-12) and exact > 0
    assert generated == pytest.approx(exact, rel=1e-9, abs=1e-12)
    assert check_certificate(certificate_document(res))["verdict"] == "refuted"


# --------------------------------------------------------------------------- tampering


@pytest.fixture(scope="module")
def doc(setting):
    fns, sc, base, conds = setting
    res = certify_condition(fns, conds["derived law, d = 0.1"], base, sc, budget=150)
    d = certificate_document(res)
    assert check_certificate(d)["verdict"] == "refuted"
    return d


def _first(tree, status):
    stack = [tree]
    while stack:
        node = stack.pop()
        if "split" in node:
            stack += node["children"]
        elif node["status"] == status:
            return node
    raise AssertionError(status)


def test_tampered_bound_is_rejected(doc):
    bad = copy.deepcopy(doc)
    leaf = _first(bad["tree"], "certified")
    leaf["upper"] = str(Fraction(leaf["upper"]) * 2 - 1)  # a stronger claim than the bound gives
    with pytest.raises(CertificateError, match="stated upper bound"):
        check_certificate(bad)


def test_tampered_status_is_rejected(doc):
    bad = copy.deepcopy(doc)
    leaf = _first(bad["tree"], "refuted")
    leaf.update(status="certified", form="naive", fix=[], upper="-1")
    with pytest.raises(CertificateError):
        check_certificate(bad)


def test_removed_box_is_rejected(doc):
    bad = copy.deepcopy(doc)
    node = bad["tree"]
    while "split" not in node["children"][1]:
        node = node["children"][0]
    node["children"] = node["children"][:1]
    with pytest.raises(CertificateError, match="two children"):
        check_certificate(bad)


def test_changed_split_point_is_rejected(doc):
    bad = copy.deepcopy(doc)
    bad["tree"]["split"][1] = str(Fraction(bad["tree"]["split"][1]) + Fraction(1, 7))
    with pytest.raises(CertificateError):
        check_certificate(bad)


def test_changed_expression_is_rejected(doc):
    bad = copy.deepcopy(doc)
    bad["L_dot"]["srepr"] = bad["L_dot"]["srepr"].replace("Integer(2)", "Integer(3)", 1)
    with pytest.raises(CertificateError, match="SHA-256"):
        check_certificate(bad)
    # with its hash updated too, L_dot no longer matches the certified function
    bad["L_dot"]["sha256"] = hashlib.sha256(bad["L_dot"]["srepr"].encode()).hexdigest()
    with pytest.raises(CertificateError, match="not L_dot"):
        check_certificate(bad)


def test_changed_function_and_hashes_is_rejected(doc):
    """Both the function and L_dot changed consistently (e.g. a term dropped): the bounds no longer agree."""
    bad = copy.deepcopy(doc)
    e2 = sp.Symbol("e2", real=True)
    for key in ("L_dot", "certified_function"):
        e = eval(bad[key]["srepr"], {**sp.__dict__})  # noqa: S307 - our own test data
        e = e - 5 * e2**2
        bad[key]["srepr"] = sp.srepr(e)
        bad[key]["sha256"] = hashlib.sha256(bad[key]["srepr"].encode()).hexdigest()
    with pytest.raises(CertificateError):
        check_certificate(bad)


# --------------------------------------------------------------------------- the command line


@pytest.mark.slow
def test_cli_certify_writes_certificates_that_the_checker_accepts(tmp_path, capsys):
    import gzip
    import json

    from toolbox.__main__ import main

    out = tmp_path / "rep"
    rc = main(["verify", "--controller", "nn", "--samples", "200", "--starts", "0", "--no-trajectories",
               "--no-figures", "--quiet", "--certify", "--budget", "250", "--out", str(out)])
    assert rc == 0
    files = sorted(p.name for p in out.glob("certificate-*.json.gz"))
    assert "certificate-derived-law-d-0.json.gz" in files and len(files) == 5  # the nn conditions
    data = json.loads((out / "verify.json").read_text())
    by_label = {c["label"]: c for c in data["certificates"]}
    assert by_label["derived law, d = 0"]["verdict"] == "certified"
    assert "timings_s" not in by_label["derived law, d = 0"]  # volatile: in provenance.json
    assert "## Certificates" in (out / "verify.md").read_text()
    capsys.readouterr()
    path = out / "certificate-derived-law-d-0.json.gz"
    assert main(["verify", "--check-certificate", str(path)]) == 0
    assert "verifies" in capsys.readouterr().out
    doc = json.loads(gzip.decompress(path.read_bytes()))
    doc["summary"]["verdict"] = "refuted"
    bad = tmp_path / "bad.json.gz"
    bad.write_bytes(gzip.compress(json.dumps(doc).encode()))
    assert main(["verify", "--check-certificate", str(bad)]) == 2
    assert "stated verdict" in capsys.readouterr().err


def test_cli_rejects_bad_budget_and_alpha(tmp_path, capsys):
    from toolbox.__main__ import main

    rc = main(["verify", "--no-trajectories", "--certify", "--budget", "0", "--alpha", "x",
               "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--budget" in err and "--alpha" in err
    assert main(["verify", "--no-trajectories", "--ultimate", "--out", str(tmp_path / "o")]) == 2
    assert "--ultimate needs --certify" in capsys.readouterr().err
    assert main(["verify", "--check-certificate", str(tmp_path / "missing.json.gz")]) == 2
    assert "cannot read the certificate" in capsys.readouterr().err


# --------------------------------------------------------------------------- ultimate bounds (section 2)


def test_ultimate_level_of_a_known_2d_system():
    """L = x^2 + y^2, L_dot = 1/10 - L: L_dot < 0 exactly on {L > 1/10}; the tracking bound is sqrt(1/10)."""
    import math

    from toolbox.analysis.ultimate import ultimate_level

    x, y = sp.symbols("x y", real=True)
    p = Problem(names=("x", "y"), variables=(x, y), lo=(Fraction(-2),) * 2, hi=(Fraction(2),) * 2,
                f=sp.Rational(1, 10) - x**2 - y**2, squares=sp.Integer(0), alpha=Fraction(0))
    r = ultimate_level(p, x**2 + y**2, state=[0, 1], xy=(0, 1), k=Fraction(1), budget=400)
    assert r.bound and r.level_region == 4  # the least L on the faces x = +-2, y = +-2
    assert Fraction(1, 10) <= r.level <= Fraction(12, 100)  # sound (>= the true 1/10) and tight
    assert math.sqrt(0.1) <= r.radius_m <= math.sqrt(0.12) + 1e-12
    with pytest.raises(ValueError, match="not shown"):
        ultimate_level(p, x**2 + y**2, state=[0, 1], xy=(0, 1), k=Fraction(2), budget=10)


def test_ultimate_bound_of_d01_is_obstructed_by_phitilde(setting):
    """d = 0.1: L_dot = 0 at e = 0 for every phi_tilde, where L = 3 * 20^2 / 2 = 600 > c_R = 4 k1 / k2."""
    from toolbox.analysis.ultimate import condition_ultimate

    fns, sc, base, conds = setting
    r = condition_ultimate(fns, conds["derived law, d = 0.1"], base, sc, budget=30)
    k1, k2 = sc.gains.k1, sc.gains.k2
    assert float(r.level_region) == pytest.approx(4 * k1 / k2, rel=1e-12)  # the e3 = +-pi face
    assert not r.bound and r.radius_m is None
    ob = r.obstruction
    assert ob["no_level_below_c_R"] and ob["L"] == pytest.approx(3 * 20.0**2 / 2, rel=1e-12)
    assert Fraction(ob["L_dot_lower"]) >= 0 and r.level >= Fraction(600)


def test_tanh_layer_refuted_at_a_given_point_inside_the_layer(setting):
    """The thin tanh layer (|e4| < eps atanh(b_d / k_d)) is refuted through a given point (in verify:
    the sampling / IPOPT worst point), certified there and re-checked; a tampered bound is rejected."""
    import math

    fns, sc, base, conds = setting
    cond = conds["derived law, tanh layer eps = 0.05"]
    names = condition_problem(fns, cond, base, sc).names
    pt = dict.fromkeys(names, 0.0)
    pt.update(e4=0.01, taud_1=0.8, v_r=0.5)
    z = [pt[n] for n in names]
    k4, kd = sc.gains.K4[0], sc.gains.kd[0]
    expected = 0.8 * 0.01 - kd * 0.01 * math.tanh(0.01 / 0.05) - k4 * 0.01**2  # the other terms vanish there
    assert expected > 0
    res = certify_condition(fns, cond, base, sc, budget=5, seeds=[z])
    assert res.verdict == "refuted" and len(res.seeded) == 1
    exact, generated = _independent_ldot(setting, cond, res.seeded[0]["point"])
    assert exact == pytest.approx(expected, rel=1e-9) and generated == pytest.approx(expected, rel=1e-9)
    assert float(Fraction(res.seeded[0]["lower"])) == pytest.approx(expected, rel=1e-9)
    doc = certificate_document(res)
    assert check_certificate(doc)["verdict"] == "refuted"
    doc["counterexamples"][0]["lower"] = "1"
    with pytest.raises(CertificateError, match="counterexamples"):
        check_certificate(doc)


def test_certificate_is_bound_to_the_derivation(doc):
    """A consistent certificate about another function (here: the constants' d changed) is rejected
    by the rebuild of L_dot from the derivation; without the binding it would verify."""
    out = check_certificate(doc)
    assert out["bound_to"] and "paper" in out["bound_to"]
    bad = copy.deepcopy(doc)
    bad["source"]["constants"]["d"] = 0.2
    with pytest.raises(CertificateError, match="not the derivation's L_dot"):
        check_certificate(bad)
    assert check_certificate(bad, bind=False)["verdict"] == "refuted"


def test_tampered_monotonicity_step_is_rejected(doc):
    bad = copy.deepcopy(doc)
    stack, leaf = [bad["tree"]], None
    while stack and leaf is None:
        node = stack.pop()
        if "split" in node:
            stack += node["children"]
        elif node["status"] == "certified" and any(i < 5 for i, _ in node.get("fix", [])):
            leaf = node  # a step in an error coordinate (g depends on it: its partial is not 0)
    assert leaf is not None
    k = next(k for k, (i, _) in enumerate(leaf["fix"]) if i < 5)
    i, side = leaf["fix"][k]
    leaf["fix"][k] = [i, "lo" if side == "hi" else "hi"]
    with pytest.raises(CertificateError, match="partial of g"):
        check_certificate(bad)
