"""The settings of the NMPC controllers (``nmpc``, ``nmpc-rti``, ``nmpc-oracle``): the
scenario's optional ``[nmpc]`` table, as a frozen, validated record.

It lives in the model layer (plain Python, no CasADi) so that :mod:`toolbox.model.scenario`
validates the ``[nmpc]`` table when a scenario is loaded; the optimal control problem built
on it is :mod:`toolbox.design.nmpc`, the closed loop :mod:`toolbox.sim.nmpc`.

Keys (all optional; the defaults are the dataclass defaults below, each a ``# choice:``)::

    [nmpc]
    N = 20                 # horizon (control periods)
    control_period = 0.05  # s, a multiple of the scenario's dt
    substeps = 1           # RK4 sub-steps per control period in the prediction model
    q_position = 10.0      # weight on |p - p_r|^2 (world frame)
    q_heading = 1.0        # weight on |(cos th - cos th_r, sin th - sin th_r)|^2 = 2 (1 - cos e3)
    q_speed = [1.0, 1.0]   # weights on (v - v_r)^2, (omega - omega_r)^2
    r_torque = 0.01        # weight on |tau|^2 (wheel torques)
    terminal_weight = 10.0 # the terminal cost is terminal_weight x the stage's state terms
    solver = "fatrop"      # NLP solver of nmpc / nmpc-oracle: "fatrop" (falls back to "ipopt") | "ipopt"
    max_iter = 100         # NLP iterations per control period (the RTI variant always does one SQP step)
    tol = 1e-6             # NLP tolerance
    torque_bound = 5.0     # N m, |wheel torque| bound of the OCP when the scenario has no torque_limit
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

from toolbox.core import checks
from toolbox.errors import UsageError

__all__ = ["NMPC_SOLVERS", "NMPC_KEYS", "NMPCSettings", "parse_nmpc_table"]

#: the NLP solvers of the full-NLP variants ("fatrop" falls back to "ipopt" when it is not
#: available or fails to build)
NMPC_SOLVERS = ("fatrop", "ipopt")


@dataclass(frozen=True)
class NMPCSettings:
    """The NMPC settings (see the module docstring); invalid values raise a
    :class:`~toolbox.errors.UsageError` naming every bad one."""

    # choice: 20 periods of 0.05 s = a 1 s look-ahead: twice the time constant of the Kanayama
    # loop of the scenarios (k2 = 3 s^-1...), and 20 stages keep a fatrop solve at ~1-3 ms
    N: int = 20
    # choice: 20 Hz, the lower end of the 20-50 Hz: the cheapest rate at which the line,
    # circle and ellipse scenarios are tracked (a faster period costs solves, not accuracy)
    control_period: float = 0.05
    # choice: one RK4 step over 0.05 s: the robot's fastest mode (speed loop without feedback,
    # Mbar^-1 Cbar) is slow compared with it, so a sub-step changes the prediction by < 1e-4 m
    substeps: int = 1
    # choice: position error dominates (it is the study's headline metric); 10 : 1 against the
    # heading term so the robot may turn away from theta_r to close a cross-track offset
    q_position: float = 10.0
    q_heading: float = 1.0
    # choice: speeds weighted as 1 (m/s)^-2 and 1 (rad/s)^-2: they keep the plan near the
    # reference speeds without competing with the position term
    q_speed: tuple[float, float] = (1.0, 1.0)
    # choice: a small torque weight: regularises the OCP (strictly convex in tau) while costing
    # ~1e-3 m of tracking (a feed-forward torque is needed only where the reference accelerates)
    r_torque: float = 0.01
    # choice: a 10x terminal weight stands in for the cost beyond the 1 s horizon
    terminal_weight: float = 10.0
    # choice: fatrop, the structure-exploiting interior-point solver in the CasADi wheel
    solver: str = "fatrop"
    # choice: 100 iterations: a warm-started solve takes 3-15; a cap that is reached is a failure
    max_iter: int = 100
    # choice: 1e-6, far below the metrics' resolution (mm)
    tol: float = 1e-6
    # choice: 5 N m when the scenario has no torque_limit: 2.5x the largest torque the
    # computed-torque law uses on the line scenario (1.95 N m, in its initial transient), so the
    # bound is inactive in tracking and active only while the initial offset is closed
    torque_bound: float = 5.0

    def __post_init__(self) -> None:
        problems = _problems(asdict(self), "nmpc")
        if problems:
            raise UsageError(problems)
        object.__setattr__(self, "q_speed", tuple(float(v) for v in self.q_speed))

    def to_table(self) -> dict:
        """The values as a ``[nmpc]`` TOML table (JSON-able)."""
        d = asdict(self)
        d["q_speed"] = list(self.q_speed)
        return d

    def replace(self, **changes: Any) -> "NMPCSettings":
        return NMPCSettings(**{**asdict(self), **changes})


NMPC_KEYS = tuple(f.name for f in fields(NMPCSettings))


def _problems(values: Mapping[str, Any], where: str) -> list[str]:
    p: list[str] = []
    pre = f"{where}." if where else ""

    def integer(name, lo, hi):
        v = values.get(name)
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            p.append(f"{pre}{name} must be an integer in [{lo}, {hi}], got {checks.show(v)}")

    def number(name, positive):
        v = checks.as_float(values.get(name))
        if v is None or isinstance(values.get(name), bool) or not math.isfinite(v) or (v <= 0 if positive else v < 0):
            p.append(f"{pre}{name} must be a finite number {'> 0' if positive else '>= 0'}, "
                     f"got {checks.show(values.get(name))}")

    integer("N", 1, 1000)
    integer("substeps", 1, 100)
    integer("max_iter", 1, 10000)
    for name in ("control_period", "tol", "torque_bound"):
        number(name, True)
    for name in ("q_position", "q_heading", "r_torque", "terminal_weight"):
        number(name, False)
    qs: Any = values.get("q_speed")
    entries = list(qs) if isinstance(qs, (list, tuple)) else []
    floats = [checks.as_float(v) for v in entries]
    if len(entries) != 2 or any(f is None or not f >= 0 for f in floats):
        p.append(f"{pre}q_speed must be 2 finite numbers >= 0, got {checks.show(qs)}")
    if values.get("solver") not in NMPC_SOLVERS:
        p.append(f"{pre}solver must be one of {', '.join(NMPC_SOLVERS)}, got {checks.show(values.get('solver'))}")
    return p


def parse_nmpc_table(table: Mapping[str, Any], problems: list[str]) -> NMPCSettings | None:
    """The settings of a scenario's ``[nmpc]`` table (unknown keys are reported by the
    scenario's key check); every bad value goes to ``problems`` (None then)."""
    values = {**asdict(NMPCSettings()), **{k: v for k, v in table.items() if k in NMPC_KEYS}}
    mine = _problems(values, "nmpc")
    if mine:
        problems.extend(mine)
        return None
    return NMPCSettings(**values)
