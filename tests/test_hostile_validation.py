"""Holes a hostile test found (issue 19, point 6): model validation before any SymPy solve,
type checks at the front door.  Each test failed on the code before its fix."""
from __future__ import annotations

import dataclasses
import time

import pytest
import sympy as sp

from derivation import symbols as S
from derivation.dynamics import derive_dynamics
from derivation.model import ModelError
from derivation.models import check_model, com, paper
from toolbox.errors import UsageError
from toolbox.model.loader import ModelReferenceError, resolve_model


def _with_chassis(name: str, **changes):
    base = com()
    return dataclasses.replace(base, name=name, bodies=(dataclasses.replace(base.bodies[0], **changes),))


# --------------------------------------------------------------------------- 1. before any SymPy solve


def test_singular_mass_matrix_is_named_before_the_solve():
    """A chassis without mass or inertia: Mbar = 0.  Before: derive_dynamics raised SymPy's
    NonInvertibleMatrixError from Mbar.LUsolve; check_model accepted the model."""
    model = _with_chassis("massless", mass=0, inertia=0)
    with pytest.raises(ModelError, match=r"Mbar = S\^T M S is not positive definite") as exc:
        check_model(model)
    assert "carries no kinetic energy" in str(exc.value)
    with pytest.raises(ModelError, match="not positive definite"):
        derive_dynamics(model)
    with pytest.raises(ModelReferenceError, match="not positive definite"):
        resolve_model(model)


def test_mass_matrix_without_yaw_inertia_is_singular():
    """All the mass on the wheel axle, no inertia (the paper's robot with I = m d^2): turning
    on the spot (v = 0, omega != 0) moves no mass, so Mbar = diag(m, 0) is singular although
    the mass is positive."""
    base = paper()
    model = dataclasses.replace(base, name="no-yaw", bodies=(dataclasses.replace(base.bodies[0], inertia=0),))
    with pytest.raises(ModelError, match="not positive definite"):
        check_model(model)
    # the same body on the pose point, a distance d ahead of the axle, turns with m d^2
    check_model(_with_chassis("ahead", inertia=0))


def test_singular_frame_is_named_before_the_solve():
    """The constraint is the forward speed itself: [A; V] is singular, S does not exist."""
    base = com()
    forward = sp.cos(S.theta) * S.xdot + sp.sin(S.theta) * S.ydot
    model = dataclasses.replace(base, name="no-frame", constraints=(2 * forward,))
    with pytest.raises(ModelError, match=r"the frame \[A; V\] .* is singular"):
        check_model(model)


def test_huge_expression_is_refused_at_once():
    """An inertia of ~300 nodes took 90 s of derivation (the hostile one: a traceback after 160 s)."""
    huge = S.I * sum(S.d**k / sp.factorial(k) for k in range(60))
    model = _with_chassis("huge", inertia=huge)
    t0 = time.perf_counter()
    with pytest.raises(ModelError, match="body chassis: inertia: expression too large"):
        check_model(model)
    with pytest.raises(ModelError, match="expression too large"):
        derive_dynamics(model)
    assert time.perf_counter() - t0 < 5


def test_too_many_coordinates_are_refused():
    from derivation.model import coordinate

    extra = tuple(coordinate(f"z{i}") for i in range(20))
    model = dataclasses.replace(com(), name="many", coordinates=com().coordinates + extra)
    with pytest.raises(ModelError, match="23 generalized coordinates"):
        check_model(model)


# --------------------------------------------------------------------------- 2. accepted though wrong


@pytest.mark.parametrize("changes, text", [
    ({"mass": -3}, "body chassis: mass -3 must be a real number >= 0"),
    ({"mass": -S.m}, "body chassis: mass -m is negative"),
    ({"mass": S.m * (2 + sp.sin(S.theta))}, "depends on theta (a coordinate or a rate)"),
    ({"mass": S.m * (1 + S.x**2)}, "depends on x (a coordinate or a rate)"),
    ({"mass": 3}, "the term 3 carries no physical parameter"),
    ({"inertia": S.I + 1}, "the term 1 carries no physical parameter"),
])
def test_wrong_masses_are_refused(changes, text):
    with pytest.raises(ModelError) as exc:
        check_model(_with_chassis("wrong", **changes))
    assert text in str(exc.value)


def test_negative_inertia_at_the_nominal_values_is_refused():
    I_c = sp.Symbol("I_c", positive=True)
    base = com()
    model = dataclasses.replace(
        base, name="neg-nominal", parameters=(*base.parameters, I_c), nominal={"m": 10.0, "d": 1.0, "I_c": 1.0},
        bodies=(dataclasses.replace(base.bodies[0], inertia=I_c - S.m * S.d**2),))
    with pytest.raises(ModelError, match="inertia I_c - d\\*\\*2\\*m is negative at the nominal values"):
        check_model(model)
    ok = dataclasses.replace(model, nominal={"m": 10.0, "d": 0.1, "I_c": 1.0})
    assert check_model(ok).name == "neg-nominal"


EXITING = '''
import sys
from derivation.models import com

def quits():
    sys.exit(0)

def robot():
    return com()
'''


def test_factory_calling_sys_exit_is_an_error_naming_it(tmp_path):
    from tests.conftest import run_cli

    path = tmp_path / "robots.py"
    path.write_text(EXITING)
    with pytest.raises(ModelReferenceError, match=r"robots.py:quits' called sys.exit\(0\) instead of returning"):
        resolve_model(f"{path}:quits")
    res = run_cli(["simulate", "--scenario", "line", "--controller", "nn", "--model", f"{path}:quits",
                   "--set", "T=0.5", "--out", str(tmp_path / "out")])
    assert res.code == 2, (res.code, res.stderr)
    assert "called sys.exit(0)" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "out").exists()


def test_model_file_exiting_at_import_is_an_error(tmp_path):
    path = tmp_path / "exits.py"
    path.write_text("import sys\nsys.exit(3)\n")
    with pytest.raises(ModelReferenceError, match=r"called sys.exit\(3\) while being imported"):
        resolve_model(f"{path}:robot")


def test_cli_singular_model_exits_2_without_traceback(tmp_path):
    from tests.conftest import run_cli

    path = tmp_path / "robots.py"
    path.write_text("import dataclasses\nfrom derivation.models import com\n"
                    "def robot():\n    b = com().bodies[0]\n"
                    "    return dataclasses.replace(com(), name='flat', bodies=(dataclasses.replace(b, mass=0, "
                    "inertia=0),))\n")
    for argv in (["simulate", "--scenario", "line", "--controller", "nn", "--set", "T=0.5"], ["linearize"]):
        res = run_cli([*argv, "--model", f"{path}:robot", "--out", str(tmp_path / "out")])
        assert res.code == 2, (argv, res.code, res.stderr[-2000:])
        assert "not positive definite" in res.stderr and "Traceback" not in res.stderr
