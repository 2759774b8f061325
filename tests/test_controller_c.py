"""``codegen --controller NAME --scenario S``: the complete sampled controller in C99 (state struct,
init, step, weight integrator, reference table), compiled with ``gcc -std=c99 -Wall -Werror -O2``
around the simulation's plant (``main.c``) and compared with ``simulate(control_period=Tc)`` +
``compute_metrics``, an independent computation (the simulator's compiled step in its C or CasADi
engine, and the metrics module).

Tolerances.  The generated controller evaluates the same SX expression as the simulator's step
with the same constants and reference samples, and ``main.c`` the same plant expressions in the
same order: the pose comes out bit for bit (measured: 0 on every case here).  The test allows
:data:`POSE_ATOL` = 1e-12 (not a last-bit verdict); the IAE differs only in the summation (the
metrics kernel's compensated sum, ``main.c``'s plain one): measured <= 2e-15 relative, allowed
:data:`IAE_RTOL` = 1e-12.
"""
from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from tests.conftest import run_cli
from toolbox.analysis.metrics import compute_metrics
from toolbox.sim.simulate import simulate
from toolbox.sim.stepwise import make_controller

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

POSE_ATOL = 1e-12
IAE_RTOL = 1e-12
GCC = ["gcc", "-std=c99", "-Wall", "-Werror", "-O2"]
#: controller -> (scenario, overrides, control period); the events inside the short runs
CASES = {
    "nn": ("circle", {"T": 0.5}, 0.01),
    "kinematic": ("line", {"T": 0.6, "friction.step.time": 0.3}, 0.005),
    "computed-torque": ("ellipse", {"T": 0.6, "payload.time": 0.3}, 0.002),
    "fierro-lewis": ("circle", {"T": 0.3}, 0.01),
}


def _sets(scenario, overrides, period):
    out = ["--scenario", scenario, "--set", f"control_period={period!r}"]
    for k, v in overrides.items():
        out += ["--set", f"{k}={v!r}"]
    return out


def _build(d, stem, extra=()):
    exe = d / "main"
    run = subprocess.run([*GCC, "main.c", f"{stem}_controller.c", f"{stem}_plant.c", *extra, "-lm", "-o", str(exe)],
                         cwd=d, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    return exe


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """controller -> (folder, output of main as a dict)."""
    out = {}
    for name, (scenario, over, period) in CASES.items():
        d = tmp_path_factory.mktemp(f"ctl-{name}")
        (d / "notes.txt").write_text("mine\n")
        run = run_cli(["codegen", "--controller", name, *_sets(scenario, over, period), "--out", d])
        assert run.code == 0, run.stderr
        stem = name.replace("-", "_")
        exe = _build(d, stem)
        res = subprocess.run([str(exe)], capture_output=True, text=True, check=True)
        out[name] = (d, dict(line.split(" ", 1) for line in res.stdout.splitlines()))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CASES))
def test_the_c_controller_around_the_plant_reproduces_simulate(built, name):
    scenario, over, period = CASES[name]
    d, printed = built[name]
    stem = name.replace("-", "_")
    assert sorted(p.name for p in d.iterdir() if p.suffix in (".c", ".h", ".txt")) == sorted(
        ["README.txt", "main.c", "notes.txt", f"{stem}_controller.c", f"{stem}_controller.h", f"{stem}_plant.c",
         f"{stem}_plant.h"])
    assert (d / "notes.txt").read_text() == "mine\n"
    res = simulate(scenario=scenario, controller=name, overrides=over, control_period=period)
    m = compute_metrics(res)
    iae = float(printed["iae_position"])
    assert abs(iae - m["iae_position"]) <= IAE_RTOL * m["iae_position"]
    assert abs(float(printed["final_position_error"]) - m["final_position_error"]) <= POSE_ATOL
    pose = np.array(printed["final_pose"].split(), dtype=float)
    np.testing.assert_allclose(pose, res.q[-1, :3], rtol=0, atol=POSE_ATOL)
    # the run is not trivial: the robot moved (0.047 m or more in these runs)
    assert np.hypot(*(pose[:2] - res.q[0, :2])) > 0.02


C_API = r"""
#include <stdio.h>
#include "nn_controller.h"
int main(void) {
  nn_state s, before;
  double q0[3] = {%(q0)s}, nu0[2] = {%(nu0)s}, q1[3] = {%(q1)s}, nu1[2] = {%(nu1)s}, tau[2];
  int rc_grid, rc_time, rc_ok0, rc_ok1, rc_nan, same = 1;
  unsigned i;
  double bad[3] = {0.0, 0.0, 0.0};
  nn_init(&s);
  rc_ok0 = nn_step(&s, 0.0, q0, nu0, tau);
  printf("tau0 %%.17g %%.17g\n", tau[0], tau[1]);
  before = s;
  rc_grid = nn_step(&s, 0.0105, q1, nu1, tau);   /* not a grid time */
  rc_time = nn_step(&s, 0.0, q1, nu1, tau);      /* not after the previous step */
  bad[0] = 0.0 / 0.0;
  rc_nan = nn_step(&s, 0.02, bad, nu1, tau);
  for (i = 0; i < sizeof s; ++i) same &= ((unsigned char *)&s)[i] == ((unsigned char *)&before)[i];
  rc_ok1 = nn_step(&s, %(t1)s, q1, nu1, tau);      /* several control periods later: W over every dt */
  printf("tau1 %%.17g %%.17g\n", tau[0], tau[1]);
  printf("W %%.17g %%.17g %%.17g\n", s.W[0], s.W[1], s.W[2]);
  printf("codes %%d %%d %%d %%d %%d %%d\n", rc_ok0, rc_grid, rc_time, rc_nan, rc_ok1, same);
  return 0;
}
"""


@pytest.mark.slow
def test_step_follows_the_stepwise_controller_and_rejects_bad_times(built, tmp_path):
    """The C step against toolbox.make_controller's step (the Python object) on the same inputs,
    with an irregular gap (37 steps of dt: the weights over every step); bad calls leave the state."""
    d, _ = built["nn"]
    scenario, over, period = CASES["nn"]
    q0, nu0, q1, nu1, t1 = [0.1, -0.2, 0.3], [0.2, 0.1], [0.15, -0.1, 0.35], [0.4, 0.2], 0.037
    src = C_API % {"q0": ", ".join(map(repr, q0)), "nu0": ", ".join(map(repr, nu0)), "q1": ", ".join(map(repr, q1)),
                   "nu1": ", ".join(map(repr, nu1)), "t1": repr(t1)}
    for f in ("nn_controller.c", "nn_controller.h"):
        shutil.copy(d / f, tmp_path / f)
    (tmp_path / "api.c").write_text(src)
    exe = tmp_path / "api"
    run = subprocess.run([*GCC, "-Wno-div-by-zero", "api.c", "nn_controller.c", "-lm", "-o", str(exe)], cwd=tmp_path,
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    out = dict(line.split(" ", 1) for line in subprocess.run([str(exe)], capture_output=True, text=True,
                                                             check=True).stdout.splitlines())
    ok, err_grid, err_time, err_input = 0, 2, 1, 3
    assert [int(c) for c in out["codes"].split()] == [ok, err_grid, err_time, err_input, ok, 1]
    ctl = make_controller("nn", scenario=scenario, overrides=over, control_period=period)
    ctl.reset()
    tau0 = ctl.step(0.0, q0, nu0)
    tau1 = ctl.step(t1, q1, nu1)
    np.testing.assert_allclose(np.array(out["tau0"].split(), dtype=float), tau0, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(np.array(out["tau1"].split(), dtype=float), tau1, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(np.array(out["W"].split(), dtype=float), ctl.state.W, rtol=1e-13, atol=1e-13)
    assert not np.allclose(ctl.state.W, ctl.settings.W0)  # the weights did move


def test_solver_controllers_and_noisy_scenarios_are_refused_with_reasons(tmp_path):
    run = run_cli(["codegen", "--controller", "nmpc", "--scenario", "circle", "--out", tmp_path / "a"])
    assert run.code == 2
    assert "optimal control problem" in run.stderr and "nmpc-rti" in run.stderr
    run = run_cli(["codegen", "--controller", "nn", "--scenario", "circle", "--set", "T=0.1",
                   "--set", "noise.std_pose=0.01", "--out", tmp_path / "b"])
    assert run.code == 2 and "measurement noise" in run.stderr
    run = run_cli(["codegen", "--controller", "nn", "--set", "T=0.1", "--out", tmp_path / "c"])
    assert run.code == 2 and "--set applies with --scenario only" in run.stderr
    run = run_cli(["codegen", "--controller", "nn", "--scenario", "circle", "--robust", "tanh", "--set", "robust=sign",
                   "--n-h", "3", "--out", tmp_path / "d"])
    assert run.code == 2
    assert "--robust and --set robust= both" in run.stderr and "--n-h applies to the law alone" in run.stderr
    assert not (tmp_path / "a").exists() and not (tmp_path / "d").exists()
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists() and not (tmp_path / "c").exists()
