"""Controllers: one protocol, a registry with descriptions.

A :class:`Controller` is data (name, description, what it needs) plus one
symbolic method, :meth:`Controller.law`, that maps the *measured* signals of a
simulation step to a :class:`Command` (wheel torques ``tau = Bbar^-1 tau_bar``,
or a velocity for the kinematic robot; the weight rate ``Wdot``; the velocity
command ``v_c`` of (21)).  The law is written over the generated SX functions of
:mod:`toolbox.codegen.functions` and is inlined into the one-step function of the
simulator (so it costs nothing at run time beyond its arithmetic).

Runtime options never change the generated code: the robust term
(``'sign'``, ``'tanh'``, ``'none'``), epsilon and the learning-law sign are the
``switches`` input ``[sigma_W, rho_sign, rho_tanh, kappa, epsilon]``; gains and
Gamma are the ``gains`` input.  ``nn`` and ``nn-printed`` therefore share one
compiled step (their ``family`` is ``'nn'``).

=========================  ============================================================
name                       law
=========================  ============================================================
``nn``                     the derived laws: tau_bar = Y(v_c, vdot_c) W + K4 e_c - gamma,
                           gamma = -k_d rho(e_c) - kappa c_kin (kappa = 1), Wdot derived
                           (sigma_W = +1); rho = sgn | tanh(./eps) | none
``nn-printed``             identical except the learning sign of the printed (38) (sigma_W = -1)
``nn-literal``             (25), (26), (29), (38) exactly as printed (see below)
``fierro-lewis``           Fierro & Lewis (1998): tau_bar = W^T sigma(V^T x) + K4 e_c - gamma, two-layer
                           network tuned on line (derivation.fierro_lewis; settings: toolbox.model.fierro_lewis)
``computed-torque``        tau_bar = Mbar_nom vdot_c + Cbar_nom v_c + K4 e_c, the initial
                           (nominal) model; no friction compensation, no robust term
``computed-torque-oracle`` the same with the true current model (it sees the payload drop)
``nmpc``                   nonlinear MPC on the nominal reduced dynamics (multiple shooting, RK4 over the
                           control period, torque bounds; fatrop, IPOPT as the fallback), engine 'solver'
``nmpc-rti``               the same OCP, one SQP step (qrqp, Gauss-Newton) per control period
``nmpc-oracle``            ``nmpc`` with the true current model and friction levels (a bound)
``kinematic``              tau_bar = K4 e_c: no model knowledge
``ideal-kinematic``        the kinematic robot itself: nu = v_c exactly, qdot = S(q) v_c
``lqr-kinematic``          ``kinematic`` with k1..k3 designed by LQR per scenario
=========================  ============================================================

The registry's order is the order of the reports.  Two entries are *bounds*, not
controllers one could build (``kind = "bound"``): ``computed-torque-oracle`` knows the
true current model (it sees the payload drop), ``ideal-kinematic`` has no dynamics at all
(its velocity is the command).  They frame what the realisable laws achieve.

``nn-literal``: (29) prints ``gamma = -k_d - e'_c`` with ``k_d`` a diagonal
*matrix* minus a vector, which is undefined; the most literal runnable reading
takes ``-diag(k_d)`` as the vector ``-[kd_1, kd_2]`` (a constant torque bias of
``+k_d`` in (25)), with ``e'_c = [e4, k1 e5 / (k3 k3 v_r)]`` and the printed
learning sign of (38).  The robust option does not apply to it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from toolbox.errors import UsageError

if TYPE_CHECKING:  # the registry is plain data: CasADi is imported by Controller.law only
    import casadi as ca

__all__ = ["ROBUST_CHOICES", "KINDS", "ENGINES", "OUTPUTS", "Command", "Signals", "Controller", "CONTROLLERS",
           "get_controller", "controller_names"]

#: robust term -> (rho_sign, rho_tanh)
ROBUST_CHOICES = {"sign": (1.0, 0.0), "tanh": (0.0, 1.0), "none": (0.0, 0.0)}
#: ``Controller.kind``: a law one could build, or a bound that uses what no real controller has
KINDS = ("controller", "bound")
#: ``Controller.output``: wheel torques (the robot's dynamics are simulated) or a velocity
#: (the kinematic robot)
OUTPUTS = ("torque", "velocity")
#: the symbolic laws of :meth:`Controller.law`
_FAMILIES = ("nn", "nn_literal", "computed_torque", "kinematic", "ideal_kinematic", "fierro_lewis", "nmpc")
#: ``Controller.engine``: ``'step'`` = the law is SX, inlined into the compiled RK4 step of the
#: simulator; ``'solver'`` = an optimisation-based law (NMPC) solved at its own control period by
#: :mod:`toolbox.sim.nmpc` while the plant integrates at dt (no :meth:`Controller.law`)
ENGINES = ("step", "solver")


@dataclass(frozen=True)
class Signals:
    """What a control law sees in one evaluation (all SX).

    ``q``, ``nu``: the measured state (noise included) in the controller model's
    coordinates; ``params``: the physical parameters the controller assumes (the
    nominal ones, or the true current ones for an oracle)."""

    q: ca.SX
    nu: ca.SX
    W: ca.SX
    ref: ca.SX
    gains: ca.SX
    switches: ca.SX
    params: ca.SX
    #: the ``settings`` input of a law that has one (``fierro_lewis``: see
    #: :mod:`toolbox.model.fierro_lewis`), else None
    settings: ca.SX | None = None


@dataclass(frozen=True)
class Command:
    """``u``: wheel torques (2), or the velocity ``[v, omega]`` for a kinematic robot;
    ``Wdot``: weight rates (empty without a learning law); ``vc``: the command (21)."""

    u: ca.SX
    Wdot: ca.SX
    vc: ca.SX


@dataclass(frozen=True)
class Controller:
    """A control law (see the module docstring for the registry): a frozen record that the
    simulator, the study and the reports read directly.

    ``name``         the registry key (CLI ``--controller``, study rows, file names)
    ``description``  one paragraph for listings and reports
    ``family``       which symbolic law (the compiled step is shared by a family)
    ``sigma_W``      learning-law sign for the ``nn`` family (+1 derived, -1 printed)
    ``learns``       has network weights and a learning law
    ``output``       ``'torque'`` or ``'velocity'`` (ideal-kinematic)
    ``true_model``   uses the true current physical parameters (oracle)
    ``lyapunov``     which Lyapunov signals are meaningful: ``('L', 'L_dot')``, ``('L',)`` or ``()``
    ``robust``       whether the robust option applies
    ``gain_design``  ``'lqr'``: k1..k3 are designed per scenario (toolbox.design.gains) instead of read
    ``kind``         ``'controller'`` or ``'bound'`` (see the module docstring)
    ``engine``       ``'step'`` (SX law in the compiled step) or ``'solver'`` (NMPC, own control period)

    Derived: :attr:`needs_dynamics` (the robot's dynamics are simulated, torques are outputs).
    """

    name: str
    description: str
    family: str
    sigma_W: float = 1.0
    learns: bool = False
    output: str = "torque"
    true_model: bool = False
    lyapunov: tuple[str, ...] = ()
    robust: bool = False
    gain_design: str | None = None
    kind: str = "controller"
    engine: str = "step"

    def __post_init__(self) -> None:
        problems = []
        if self.kind not in KINDS:
            problems.append(f"kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.engine not in ENGINES:
            problems.append(f"engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.output not in OUTPUTS:
            problems.append(f"output must be one of {', '.join(OUTPUTS)}, got {self.output!r}")
        if self.family not in _FAMILIES:
            problems.append(f"family must be one of {', '.join(_FAMILIES)}, got {self.family!r}")
        if not set(self.lyapunov) <= {"L", "L_dot"}:
            problems.append(f"lyapunov must name L and/or L_dot, got {self.lyapunov!r}")
        if problems:  # a registry entry is code, not user input: a programming error
            raise ValueError(f"controller {self.name!r}: " + "; ".join(problems))

    @property
    def needs_dynamics(self) -> bool:
        """True when the robot's dynamics are simulated and the law outputs wheel torques; False
        for the kinematic robot (``ideal-kinematic``: torques are reported as 0)."""
        return self.output == "torque"

    @property
    def is_bound(self) -> bool:
        return self.kind == "bound"

    def switches(self, robust: str = "sign", epsilon: float = 0.05) -> tuple[float, ...]:
        """The ``switches`` input ``[sigma_W, rho_sign, rho_tanh, kappa, epsilon]``."""
        if robust not in ROBUST_CHOICES:
            raise ValueError(f"unknown robust term {robust!r}; valid: {', '.join(ROBUST_CHOICES)}")
        rho_sign, rho_tanh = ROBUST_CHOICES[robust] if self.robust else (0.0, 0.0)
        return (float(self.sigma_W), rho_sign, rho_tanh, 1.0, float(epsilon))

    def law(self, model: str, s: Signals, cache=None) -> Command:
        """The symbolic control law on the controller model ``model``."""
        import casadi as ca

        from toolbox.codegen import functions as F

        if self.engine == "solver":  # an optimisation, not an expression: toolbox.sim.nmpc solves it
            raise ValueError(f"controller {self.name!r} (engine 'solver') has no symbolic law")
        empty = ca.SX(0, 1)
        if self.family == "nn":
            out = F.symbolic(model, "nn", cache)(q=s.q, nu=s.nu, W=s.W, ref=s.ref, gains=s.gains,
                                                 switches=s.switches, params=s.params)
            return Command(out["tau"], out["Wdot"], out["vc"])
        if self.family == "nn_literal":
            out = F.symbolic(model, "nn_literal", cache)(q=s.q, nu=s.nu, W=s.W, ref=s.ref, gains=s.gains,
                                                         params=s.params)
            return Command(out["tau"], out["Wdot"], out["vc"])
        if self.family == "fierro_lewis":  # n_h is structural: read from the size of the weight state
            from toolbox.model.fierro_lewis import hidden_size

            purpose = F.fierro_lewis_purpose(hidden_size(s.W.shape[0]))
            out = F.symbolic(model, purpose, cache)(q=s.q, nu=s.nu, W=s.W, ref=s.ref, gains=s.gains,
                                                    settings=s.settings, params=s.params)
            return Command(out["tau"], out["Wdot"], out["vc"])
        trk = F.symbolic(model, "tracking", cache)(q=s.q, nu=s.nu, ref=s.ref, gains=s.gains, params=s.params)
        vc = trk["vc"]
        if self.family == "ideal_kinematic":
            return Command(vc, empty, vc)
        K4 = s.gains[3:5]
        taubar = K4 * (vc - s.nu)
        if self.family == "computed_torque":
            taubar = taubar + F.symbolic(model, "nominal", cache)(q=s.q, nu=s.nu, vc=vc, vc_dot=trk["vc_dot"],
                                                                  params=s.params)["taubar"]
        elif self.family != "kinematic":  # pragma: no cover - __post_init__ checks the family
            raise ValueError(f"unknown controller family {self.family!r}")
        tau = F.symbolic(model, "wheels", cache)(q=s.q, taubar=taubar, params=s.params)["tau"]
        return Command(tau, empty, vc)


CONTROLLERS: dict[str, Controller] = {c.name: c for c in (
    Controller("nn", "derived NN law: tau_bar = Y(v_c, vdot_c) W + K4 e_c - gamma with gamma = -k_d rho(e_c) "
               "- c_kin (kinematic cross-term cancelled), derived learning law Wdot (sigma_W = +1); "
               "robust term rho = sgn | tanh(e_c/eps) | none", "nn", 1.0, True, lyapunov=("L", "L_dot"),
               robust=True),
    Controller("nn-printed", "as nn, but with the learning sign printed in (38) (sigma_W = -1)", "nn", -1.0,
               True, lyapunov=("L", "L_dot"), robust=True),
    Controller("nn-literal", "(25), (26), (29), (38) exactly as printed; (29) gamma = -k_d - e'_c read as "
               "-[kd_1, kd_2] - [e4, k1 e5/(k3 k3 v_r)] (k_d is a matrix in the text), Wdot = -Gamma Y^T e_c",
               "nn_literal", -1.0, True, lyapunov=("L",)),
    Controller("fierro-lewis", "Fierro & Lewis (1998) two-layer NN law: tau_bar = W^T sigma(V^T x) + K4 e_c - gamma, "
               "x = [1, v_c, vdot_c, nu], gamma = -K_Z (||Z||_F + Z_B) e_c - kappa c_kin, tuning laws with "
               "e-modification (derivation.fierro_lewis); n_h hidden units, settings in the scenario's "
               "[fierro_lewis] table", "fierro_lewis", 1.0, True),
    Controller("computed-torque", "tau_bar = Mbar_nom vdot_c + Cbar_nom v_c + K4 e_c with the nominal (initial) "
               "model; no friction compensation, no robust term", "computed_torque"),
    Controller("computed-torque-oracle", "computed torque with the true current model (sees the payload drop)",
               "computed_torque", true_model=True, kind="bound"),
    Controller("nmpc", "nonlinear MPC on the nominal reduced dynamics (no friction, like computed-torque): multiple "
               "shooting over N control periods (RK4, zero-order-hold torque), torque bounds, cost on position, "
               "heading (cos/sin), speed and torque; full NLP every period (fatrop, IPOPT as the fallback), warm "
               "started; settings in the scenario's [nmpc] table (toolbox.design.nmpc)", "nmpc", engine="solver"),
    Controller("nmpc-rti", "nmpc as a real-time iteration: one SQP step per control period (sqpmethod + qrqp, "
               "Gauss-Newton Hessian), warm started from the shifted previous primal-dual solution", "nmpc",
               engine="solver"),
    Controller("nmpc-oracle", "nmpc with the true current model (payload after the drop) and the true friction "
               "levels (smoothed sign) in the prediction", "nmpc", true_model=True, kind="bound", engine="solver"),
    Controller("kinematic", "tau_bar = K4 e_c: velocity-error feedback without model knowledge", "kinematic"),
    Controller("ideal-kinematic", "the kinematic robot itself: nu = v_c exactly, qdot = S(q) v_c (no dynamics, "
               "torques reported as 0)", "ideal_kinematic", output="velocity", kind="bound"),
    Controller("lqr-kinematic", "kinematic baseline (tau_bar = K4 e_c, no model knowledge) with k1, k2, k3 from "
               "LQR (Q = I, R = I, control.lqr method='scipy') on the linearised error dynamics at the scenario's "
               "operating point, projected on the Kanayama structure (toolbox.design.gains)", "kinematic",
               gain_design="lqr"),
)}


def controller_names(kind: str | None = None) -> tuple[str, ...]:
    """The registry's names in report order (only those of ``kind`` when given)."""
    if kind is not None and kind not in KINDS:
        raise UsageError(f"unknown controller kind {kind!r}; valid: {', '.join(KINDS)}")
    return tuple(n for n, c in CONTROLLERS.items() if kind is None or c.kind == kind)


def get_controller(name: str) -> Controller:
    """The registry entry ``name``; an unknown name is a :class:`~toolbox.errors.UsageError`
    (a ``ValueError``) that lists the valid ones."""
    try:
        return CONTROLLERS[name]
    except (KeyError, TypeError):
        raise UsageError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLERS)}") from None
