"""Many waypoints: the spline's linear system is solved in O(n) (banded), not as a dense n x n
matrix (20,000 waypoints took minutes and ~3 GB in ``simulate`` before), and it is still the
natural / periodic cubic spline (against SciPy's ``CubicSpline``, an independent construction)."""
import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.interpolate import CubicSpline

from toolbox.model.references import Waypoints


def _wavy(n: int) -> np.ndarray:
    x = np.arange(n) * 0.05
    return np.column_stack([x, 0.3 * np.sin(0.7 * x)])


def _ring(n: int, seed: int) -> np.ndarray:
    """``n`` points around an ellipse, unevenly spaced (knot spacings differ by up to 3x)."""
    rng = np.random.default_rng(seed)
    steps = rng.uniform(1.0, 3.0, n)
    ang = 2 * np.pi * np.cumsum(steps) / steps.sum()
    return np.column_stack([2 * np.cos(ang), np.sin(ang)]) * (1 + 0.1 * np.sin(3 * ang))[:, None]


@pytest.mark.parametrize("closed", [False, True])
@pytest.mark.parametrize("n", [3, 4, 5, 12, 300])
def test_spline_is_scipys_natural_or_periodic_cubic_spline(n, closed):
    pts = _ring(n, seed=n) if closed or n < 50 else _wavy(n)
    ref = Waypoints(tuple(map(tuple, pts)), speed=0.5, closed=closed)
    nodes = np.vstack([pts, pts[:1]]) if closed else pts
    cs = CubicSpline(ref._knots, nodes, bc_type="periodic" if closed else "natural")
    # CubicSpline.c: (4, segments, 2), highest power first; Waypoints._coef: (segments, 4, 2), c0 first
    scale = 1.0 + np.abs(cs.c).max()
    assert_allclose(ref._coef, cs.c[::-1].transpose(1, 0, 2), rtol=0, atol=1e-10 * scale)


def test_no_dense_solve_of_the_spline_system(monkeypatch):
    """The work bound without timing: no n x n matrix is formed for n waypoints (a dense solve
    is O(n^3) time and O(n^2) memory); nothing goes through NumPy's dense solver at all."""
    sizes: list[tuple[int, ...]] = []
    real_solve = np.linalg.solve

    def recording_solve(a, b):
        sizes.append(np.shape(a))
        return real_solve(a, b)

    monkeypatch.setattr(np.linalg, "solve", recording_solve)
    Waypoints(tuple(map(tuple, _wavy(400))), speed=0.5)
    Waypoints(tuple(map(tuple, _ring(400, seed=1))), speed=0.5, closed=True)
    assert sizes == []


@pytest.mark.slow
def test_twenty_thousand_waypoints_simulate_quickly(tmp_path, run_cli_subprocess):
    """The reported case end to end: a 20,000-waypoint scenario, T = 0.5 s (was minutes, now ~5 s on a
    busy machine; the generous timeout is not a benchmark, it catches the O(n^2)/O(n^3) behaviour)."""
    pts = _wavy(20_000)
    text = 'T = 0.5\ndt = 1e-3\n[reference]\ntype = "waypoints"\nspeed = 0.5\npoints = [' + ", ".join(
        f"[{float(x)!r}, {float(y)!r}]" for x, y in pts) + "]\n"
    text += ("[initial]\nx = 0.0\ny = 0.0\ntheta = 0.0\n[params]\nm = 10.0\nI = 5.0\nR = 0.5\nr = 0.05\n"
             "[gains]\nk1 = 1.0\nk2 = 3.0\nk3 = 2.0\nK4 = [18.0, 18.0]\nkd = [1.0, 1.0]\n"
             "Gamma = [1.0, 1.0, 1.0]\nW0 = [0.0, 0.0, 0.0]\n")
    path = tmp_path / "many.toml"
    path.write_text(text, encoding="utf-8")
    run = run_cli_subprocess(["simulate", "--scenario", path, "--controller", "nn", "--out", tmp_path / "out"],
                             timeout=60)
    assert run.code == 0, run.stderr
