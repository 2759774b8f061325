"""Standalone C export: the generated source compiles with plain ``gcc -c``, a
hand-written C main linked against it reproduces the Python evaluation."""

import shutil
import subprocess

import casadi as ca
import numpy as np
import pytest
from numpy.testing import assert_allclose

from toolbox.codegen.standalone import write_standalone

RTOL, ATOL = 1e-14, 1e-15
needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

X_VALUE = np.array([0.4, -1.3, 0.9])
P_VALUE = np.array([[1.5, -0.25], [0.75, 2.0]])


def demo_functions():
    x = ca.SX.sym("x", 3)
    P = ca.SX.sym("P", 2, 2)
    A = P * ca.sin(x[2]) + P.T @ ca.diag(x[:2])  # 2x2: checks column-major order
    s = ca.sumsqr(x) + ca.det(P)
    main = ca.Function("robot_ctrl", [x, P], [A, s], ["x", "P"], ["A", "s"])
    z = ca.SX.sym("z")
    aux = ca.Function("robot_aux", [z], [ca.tanh(z)], ["z"], ["t"])
    return [main, aux]


def c_array(values):
    return "{" + ", ".join(f"{v:.17g}" for v in values) + "}"


MAIN_C = r"""
#include <stdio.h>
#include <stdlib.h>
#include "robot.h"
#include "robot.h"  /* include guard */

int main(void) {
  const casadi_real x[3] = X_INIT;
  const casadi_real P[4] = P_INIT;   /* column-major */
  casadi_real A[4], s;
  casadi_int sz_arg, sz_res, sz_iw, sz_w, i;
  robot_ctrl_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  const casadi_real **arg = malloc((sz_arg + 1) * sizeof *arg);
  casadi_real **res = malloc((sz_res + 1) * sizeof *res);
  casadi_int *iw = malloc((sz_iw + 1) * sizeof *iw);
  casadi_real *w = malloc((sz_w + 1) * sizeof *w);
  arg[0] = x; arg[1] = P; res[0] = A; res[1] = &s;
  int mem = robot_ctrl_checkout();
  int status = robot_ctrl(arg, res, iw, w, mem);
  robot_ctrl_release(mem);
  if (status) return 1;
  printf("n_in %d n_out %d\n", (int)robot_ctrl_n_in(), (int)robot_ctrl_n_out());
  for (i = 0; i < 4; ++i) printf("A %.17g\n", A[i]);
  printf("s %.17g\n", s);
  free(arg); free(res); free(iw); free(w);
  return 0;
}
"""


@needs_gcc
def test_compiles_links_and_matches_python(tmp_path):
    functions = demo_functions()
    c_path, h_path = write_standalone(functions, tmp_path / "gen", "robot")
    assert (c_path.name, h_path.name) == ("robot.c", "robot.h")
    assert sorted(p.name for p in (tmp_path / "gen").iterdir()) == ["robot.c", "robot.h"]

    subprocess.run(["gcc", "-c", str(c_path), "-o", str(tmp_path / "robot.o")],
                   check=True, capture_output=True, text=True)
    main_c = tmp_path / "main.c"
    main_c.write_text(MAIN_C.replace("X_INIT", c_array(X_VALUE))
                            .replace("P_INIT", c_array(P_VALUE.ravel(order="F"))))
    exe = tmp_path / "main"
    subprocess.run(["gcc", "-I", str(h_path.parent), str(main_c), str(tmp_path / "robot.o"),
                    "-o", str(exe), "-lm"], check=True, capture_output=True, text=True)
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout

    lines = out.strip().splitlines()
    assert lines[0] == "n_in 2 n_out 2"
    A_c = np.array([float(line.split()[1]) for line in lines if line.startswith("A ")])
    s_c = float(next(line for line in lines if line.startswith("s ")).split()[1])
    A_py, s_py = functions[0](X_VALUE, P_VALUE)
    assert_allclose(A_c.reshape(2, 2, order="F"), np.array(A_py), rtol=RTOL, atol=ATOL)
    assert_allclose(s_c, float(s_py), rtol=RTOL, atol=ATOL)


def test_header_documents_inputs_and_outputs(tmp_path):
    _, h_path = write_standalone(demo_functions(), tmp_path, "robot")
    header = h_path.read_text()
    banner = header[: header.index("*/")]
    for text in ["robot_ctrl", "2 inputs, 2 outputs", "arg[0] x: 3x1", "arg[1] P: 2x2",
                 "res[0] A: 2x2", "res[1] s: 1x1", "robot_aux", "arg[0] z: 1x1",
                 "res[0] t: 1x1", "NAME_work(", "NAME(arg, res, iw, w, mem)", "-lm"]:
        assert text in banner, text
    assert "#ifndef ROBOT_H_" in header and header.rstrip().endswith("#endif /* ROBOT_H_ */")
    assert "int robot_ctrl(const casadi_real** arg" in header
    assert "int robot_aux_work(" in header


def test_rewrite_replaces_files_atomically(tmp_path):
    c1, h1 = write_standalone(demo_functions()[:1], tmp_path, "robot")
    first = c1.read_text()
    c2, h2 = write_standalone(demo_functions(), tmp_path, "robot")
    assert (c1, h1) == (c2, h2)
    assert "robot_aux" in c2.read_text() and "robot_aux" not in first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robot.c", "robot.h"]


def test_arguments_are_validated(tmp_path):
    f = demo_functions()[0]
    with pytest.raises(ValueError, match="empty"):
        write_standalone([], tmp_path, "robot")
    with pytest.raises(ValueError, match="duplicate function names: robot_ctrl"):
        write_standalone([f, f], tmp_path, "robot")
    with pytest.raises(ValueError, match="basename"):
        write_standalone([f], tmp_path, "robot-1.c")
    with pytest.raises(ValueError, match=r"functions\[1\]"):
        write_standalone([f, "robot_aux"], tmp_path, "robot")
    assert not list(tmp_path.iterdir())
