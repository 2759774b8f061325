"""The closed-loop step (fixed-step RK4) as one SX function, and whole runs inside CasADi.

One step
--------
:func:`build_step` inlines plant, controller, friction, noise, saturation and
the Lyapunov function into a single SX function (``ca.cse`` merges what the four
RK4 stages share)::

    step(x[nx], c[nc], u[nu]) -> (x_next[nx], c_next[nc] (= c), y[ny])

``x`` (accumulated)  ``[plant state, W (p), hold]`` -- ``hold = [u_hold (2), Wdot_hold (p),
                     vc_hold (2)]`` only with a zero-order hold
``c`` (per run)      ``[gains (7+p), switches (5), params_nominal (controller model),
                     params_before, params_after (plant model), f1, f2, f_step,
                     torque_limit, dt, settings]`` -- ``settings`` only for a law that has them
                     (fierro_lewis: ``[K_Z, Z_B, kappa_e, kappa, F (n_h), G (7)]``)
                     then ``antiwindup = [freeze, project, W_max, W_c (p)]`` only for a plan with
                     the learning-law remedies (:mod:`toolbox.sim.antiwindup`)
``u`` (per step)     ``[ref(t), ref(t+dt/2), ref(t+dt) (3 x 7), s_payload, s_friction,
                     noise (5: x, y, theta, v, omega), sample]``
``y`` (per step)     ``[q (nq), nu (2), W (p), tau (2), vc (2), extras...]`` -- the state at the
                     *start* of the step, the RK4-weighted torque ``(tau1 + 2 tau2 + 2 tau3 +
                     tau4) / 6`` that acts over the step, the command, then ``L``, ``L_dot``,
                     ``constraint_drift`` when the plan has them

``p``: the weight count of the plan (:meth:`StepPlan.n_weights`: the model's regressor weights
for the nn laws, ``9 n_h`` for fierro_lewis, whose hidden size ``n_hidden`` is structural); the
``gains`` part always has the controller model's layout ``7 + p_model``.

The true parameters of a step are ``params_before + s_payload (params_after -
params_before)`` (events fall on step boundaries, so they are constant within a
step); the friction levels are ``[f1, f2] + s_friction f_step``.  The controller
sees the state plus the step's noise sample; with a hold it is evaluated once,
at steps whose ``sample`` flag is 1, and the command is held otherwise;
continuous control evaluates it at every RK4 stage.  A next state with a
non-finite entry or an entry above :data:`DIVERGENCE_LIMIT` becomes NaN (and
stays NaN), so a blow-up never overflows into slow arithmetic.

Two structural choices are part of the :class:`StepPlan` (and of the compiled
step), everything else is a run-time input: the robust variant of the ``nn`` laws
(``rho_sign, rho_tanh`` fixed, so the unused ``tanh`` or ``sgn`` term is dropped:
the four stages' tanh cost ~40 % of a step), and whether the controller sees
noise (without it the controller's and the plant's ``cos(theta)``... are shared).
``sigma_W``, ``kappa``, epsilon, gains and parameters stay inputs (``nn`` and
``nn-printed`` share one step).  Instructions per step (paper model, continuous,
with ``L``): nn 861, nn + L_dot 1302, nn-literal 810, computed-torque 654,
kinematic 479, ideal-kinematic 279.

Whole runs
----------
Two engines call the step (:mod:`toolbox.sim.simulate`, ``engine=``): the C engine
(:mod:`toolbox.sim.cloop`: the step's generated C in a plain C loop, the default with a
compiler) and CasADi's, described here (the engine without a compiler, and the
reference the C engine is tested against bit for bit).  CasADi's engine, choices
measured on this machine (2 shared cores; nn step of ~860 instructions):

* What is compiled: a *block* of :data:`CHUNK` = 1000 steps (:func:`build_chunk`: a
  ``mapaccum`` of 100 steps, chained ten times), generated and compiled in one C
  file with the step (compile ~0.5-1 s, the cost of the step itself).  Compiling
  only the step and letting a run-time ``mapaccum`` call it costs ~450 ns per step
  in CasADi's virtual machine (per External call), more than the step's arithmetic
  (~420 ns in a plain C loop); the compiled block runs at ~+130 ns per step.
* The run is a ``mapaccum`` over the compiled block, unrolled (``base = -1``) for the
  few blocks of a run, built at run time for any ``N`` (the stream is padded to a
  whole number of blocks; padding steps are dropped): one CasADi call per run.
* Numbers go in and out through CasADi's zero-copy buffer interface
  (``Function.buffer``): marshalling through ``DM`` costs ~100 ns per number,
  more than a step.  Arrays are C-ordered ``(columns, rows)``, i.e. one row per step.
* The per-step stream ``u`` is shared by the runs of a batch (``map`` with
  ``reduce_in``); a batch is the block mapped over the runs
  (``map(serial, n/2)`` inside ``map(thread, 2)``), called once per block
  (:func:`run_batch`).
"""
from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import casadi as ca
import numpy as np

from toolbox.codegen import functions as F
from toolbox.model.controllers import ROBUST_CHOICES, Controller, Signals
from toolbox.model.plant import Plant
from toolbox.sim import antiwindup as AW

__all__ = ["DIVERGENCE_LIMIT", "CHUNK", "CHUNK_INNER", "StepPlan", "Layout", "layout", "build_step", "build_chunk",
           "run_function", "batch_function", "run_batch", "call_buffered", "N_STREAM", "STREAM_PARTS"]

DIVERGENCE_LIMIT = 1e6
N_REF = 7
N_NOISE = 5
#: the per-step stream ``u``, ``(name, size)`` in order: 3 reference samples, payload flag,
#: friction flag, noise, sample flag (the same for every plan: :meth:`Layout.sl` ``("u", name)``)
STREAM_PARTS = (("ref0", N_REF), ("refh", N_REF), ("ref1", N_REF), ("s_payload", 1), ("s_friction", 1),
                ("noise", N_NOISE), ("sample", 1))
N_STREAM = sum(size for _, size in STREAM_PARTS)
N_FRICTION = 3


@dataclass(frozen=True)
class StepPlan:
    """What one compiled step contains (JSON-able; part of the cache key)."""

    family: str  # controller family (controllers.Controller.family)
    output: str  # 'torque' | 'velocity'
    true_model: bool  # controller uses the true current params
    learns: bool
    controller_model: str
    plant: str  # 'reduced' | 'full' | 'kinematic'
    plant_model: str
    hold: bool  # zero-order hold (else continuous: controller at every RK4 stage)
    lyapunov: tuple[str, ...] = ()  # subset of ('L', 'L_dot')
    noise: bool = False  # the controller sees the stream's noise samples (else they are ignored)
    robust: str | None = None  # nn family: 'sign' | 'tanh' | 'none' (fixes rho_sign, rho_tanh)
    n_hidden: int = 0  # fierro_lewis family: hidden units n_h (structural: the generated law's size), else 0
    #: the learning-law remedies of :mod:`toolbox.sim.antiwindup` are compiled in (their switches and
    #: bound are the run-time part ``c["antiwindup"]``); False: the step of before, same name and key
    antiwindup: bool = False

    @property
    def name(self) -> str:
        mode = "zoh" if self.hold else "cont"
        lyap = "_" + "_".join(self.lyapunov) if self.lyapunov else ""
        oracle = "_oracle" if self.true_model else ""
        robust = f"_{self.robust}" if self.robust else ""
        noise = "_noise" if self.noise else ""
        hidden = f"_h{self.n_hidden}" if self.n_hidden else ""
        aw = "_aw" if self.antiwindup else ""
        return (f"step_{self.family}{hidden}{oracle}{robust}_{F._ident(self.controller_model)}_{self.plant}_"
                f"{F._ident(self.plant_model)}_{mode}{noise}{lyap}{aw}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["lyapunov"] = list(self.lyapunov)
        if not self.antiwindup:  # a plan without the remedies keeps the dictionary (and cache key) of before
            d.pop("antiwindup")
        return d

    @classmethod
    def for_controller(cls, controller: Controller, *, controller_model: str, plant: str, plant_model: str,
                       hold: bool, lyapunov: tuple[str, ...], noise: bool, robust: str | None,
                       n_hidden: int = 0, antiwindup: bool = False) -> "StepPlan":
        """``n_hidden``: the hidden units of a ``fierro_lewis`` law (required there, ignored otherwise);
        ``antiwindup``: compile the learning-law remedies in (a learning law of the ``nn`` laws only)."""
        fl = controller.family == "fierro_lewis"
        if fl and not (isinstance(n_hidden, int) and n_hidden >= 1):
            raise ValueError(f"a fierro_lewis plan needs n_hidden >= 1, got {n_hidden!r}")
        if antiwindup and not (controller.learns and controller.family in AW.FAMILIES):
            raise ValueError(f"the learning-law remedies apply to the {', '.join(AW.FAMILIES)} laws, "
                             f"not to {controller.name!r}")
        return cls(controller.family, controller.output, controller.true_model, controller.learns,
                   controller_model, plant, plant_model, hold, tuple(lyapunov), bool(noise),
                   robust if controller.robust else None, int(n_hidden) if fl else 0, bool(antiwindup))

    @property
    def n_settings(self) -> int:
        """Length of the law's ``settings`` input (0: the law has none)."""
        if self.family != "fierro_lewis":
            return 0
        from toolbox.model.fierro_lewis import n_settings

        return n_settings(self.n_hidden)

    def n_weights(self, cinfo: F.ModelInfo) -> int:
        """Entries of the weight state: the model's regressor weights for the nn laws, 9 n_h for
        fierro_lewis (W and V), 0 without learning."""
        if not self.learns:
            return 0
        if self.family == "fierro_lewis":
            from toolbox.model.fierro_lewis import n_weights

            return n_weights(self.n_hidden)
        return cinfo.n_weights


@dataclass(frozen=True)
class Layout:
    """Index ranges of ``x``, ``c``, ``u`` and ``y`` for a plan (pure Python, no CasADi graph)."""

    nq: int
    n_plant: int
    p: int
    x: dict
    c: dict
    u: dict
    y: dict

    @staticmethod
    def _ranges(parts) -> dict:
        out, i = {}, 0
        for name, size in parts:
            out[name] = (i, i + size)
            i += size
        out["size"] = i
        return out

    def size(self, which: str) -> int:
        return getattr(self, which)["size"]

    def sl(self, which: str, name: str) -> slice:
        a, b = getattr(self, which)[name]
        return slice(a, b)


def layout(plan: StepPlan, cinfo: F.ModelInfo, pinfo: F.ModelInfo) -> Layout:
    """Where every named part of ``x``, ``c``, ``u``, ``y`` lives (the only place that knows;
    :mod:`toolbox.sim.simulate` packs the inputs through these names)."""
    plant = Plant(plan.plant, plan.plant_model)
    nq, n_plant = pinfo.nq, plant.state_size(pinfo)
    p = plan.n_weights(cinfo)
    x = [("plant", n_plant), ("W", p)]
    if plan.hold:
        x += [("u_hold", 2), ("Wdot_hold", p), ("vc_hold", 2)]
    c = [("gains", cinfo.n_gains), ("switches", len(F.SWITCH_NAMES)), ("params_nominal", cinfo.n_params),
         ("params_before", pinfo.n_params), ("params_after", pinfo.n_params), ("friction", N_FRICTION),
         ("torque_limit", 1), ("dt", 1)]
    if plan.n_settings:  # last, so that the other parts keep their places
        c += [("settings", plan.n_settings)]
    if plan.antiwindup:  # after everything else: [freeze, project, W_max, W_c (p)]
        c += [("antiwindup", AW.n_constants(p))]
    u = list(STREAM_PARTS)
    y = [("q", nq), ("nu", 2), ("W", p), ("tau", 2), ("vc", 2)]
    y += [(name, 1) for name in plan.lyapunov]
    if plan.plant == "full":
        y += [("constraint_drift", 1)]
    R = Layout._ranges
    return Layout(nq, n_plant, p, R(x), R(c), R(u), R(y))


def _param_map(src_names, src: ca.SX, fallback_names, fallback: ca.SX) -> ca.SX:
    """The vector over ``fallback_names``, each entry taken from ``src`` when it has that name."""
    entries = []
    for j, name in enumerate(fallback_names):
        entries.append(src[src_names.index(name)] if name in src_names else fallback[j])
    return ca.vertcat(*entries)


def _coords(q: ca.SX, n_to: int) -> ca.SX:
    """Coordinates of one model in another's layout: the pose is common, further
    coordinates (wheel angles) are kept if both have them, else zeros."""
    n_from = q.shape[0]
    if n_to <= n_from:
        return q[:n_to]
    return ca.vertcat(q, ca.SX.zeros(n_to - n_from))


def build_step(plan: StepPlan, controller: Controller, cache=None) -> ca.Function:
    """The SX function of one closed-loop RK4 step (see the module docstring)."""
    cinfo = F.model_info(plan.controller_model, cache)
    pinfo = F.model_info(plan.plant_model, cache)
    lay = layout(plan, cinfo, pinfo)
    plant = Plant(plan.plant, plan.plant_model)
    x = ca.SX.sym("x", lay.size("x"))
    c = ca.SX.sym("c", lay.size("c"))
    u = ca.SX.sym("u", lay.size("u"))
    X = lambda name: x[lay.sl("x", name)]  # noqa: E731
    Cc = lambda name: c[lay.sl("c", name)]  # noqa: E731
    U = lambda name: u[lay.sl("u", name)]  # noqa: E731

    gains, switches, dt = Cc("gains"), Cc("switches"), Cc("dt")
    settings = Cc("settings") if plan.n_settings else None
    if plan.robust is not None:
        # The robust variant is structural: fixing rho_sign, rho_tanh as constants lets
        # CasADi drop the unused term (tanh costs as much as a third of the step).
        rho_sign, rho_tanh = ROBUST_CHOICES[plan.robust]
        switches = ca.vertcat(switches[0], rho_sign, rho_tanh, switches[3], switches[4])
    p_before, p_after = Cc("params_before"), Cc("params_after")
    p_true = p_before + U("s_payload") * (p_after - p_before)
    # the true parameters in the controller model's names (nominal where the plant has no such parameter)
    p_true_ctrl = _param_map(pinfo.parameters, p_true, cinfo.parameters, Cc("params_nominal"))
    p_ctrl = p_true_ctrl if plan.true_model else Cc("params_nominal")
    fr = Cc("friction")
    levels = fr[0:2] + U("s_friction") * fr[2]
    lim = Cc("torque_limit")
    # without noise the measured state *is* the state: the controller's and the
    # plant's cos(theta), sin(theta) ... are then shared (CSE)
    noise = U("noise") if plan.noise else ca.SX.zeros(N_NOISE)
    noise_q = ca.vertcat(noise[0:3], ca.SX.zeros(cinfo.nq - 3))

    def command(xp, W, ref):
        q_true = plant.coordinates(xp, pinfo)
        nu_true = plant.velocities(xp, pinfo, p_true, u=ca.SX.zeros(2), cache=cache) \
            if plant.kind != "kinematic" else ca.SX.zeros(2)
        q_m = _coords(q_true, cinfo.nq) + noise_q
        nu_m = nu_true + noise[3:5]
        cmd = controller.law(plan.controller_model, Signals(q_m, nu_m, W, ref, gains, switches, p_ctrl, settings),
                             cache)
        uc = cmd.u
        Wdot = cmd.Wdot if plan.learns else ca.SX(0, 1)
        if plan.antiwindup:  # before the clip: the law's own torque decides whether it saturates
            Wdot = AW.modified_rate(Wdot, W, uc, lim, Cc("antiwindup"), gains[7:7 + lay.p])
        if plan.output == "torque":
            uc = ca.fmin(ca.fmax(uc, -lim), lim)
        return uc, Wdot, cmd.vc

    def deriv(xp, uc):
        if plant.kind == "kinematic":
            return plant.rhs(xp, uc, pinfo, p_true, ca.SX.zeros(2), cache)
        nu_true = plant.velocities(xp, pinfo, p_true, cache=cache)
        taud = levels * ca.sign(nu_true)
        return plant.rhs(xp, uc, pinfo, p_true, taud, cache)

    xp0, W0 = X("plant"), X("W")
    h = dt
    if plan.hold:
        u_new, Wd_new, vc_new = command(xp0, W0, U("ref0"))
        smp = U("sample")
        uc = ca.if_else(smp, u_new, X("u_hold"))
        Wd = ca.if_else(smp, Wd_new, X("Wdot_hold")) if lay.p else ca.SX(0, 1)
        vc_out = ca.if_else(smp, vc_new, X("vc_hold"))
        k1 = deriv(xp0, uc)
        k2 = deriv(xp0 + h / 2 * k1, uc)
        k3 = deriv(xp0 + h / 2 * k2, uc)
        k4 = deriv(xp0 + h * k3, uc)
        xp1 = xp0 + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        W1 = W0 + h * Wd if lay.p else W0
        u_avg, u_first = uc, uc
        hold_next = [uc, Wd, vc_out]
    else:
        u1, Wd1, vc_out = command(xp0, W0, U("ref0"))
        k1 = deriv(xp0, u1)
        x2, W2 = xp0 + h / 2 * k1, W0 + h / 2 * Wd1
        u2, Wd2, _ = command(x2, W2, U("refh"))
        k2 = deriv(x2, u2)
        x3, W3 = xp0 + h / 2 * k2, W0 + h / 2 * Wd2
        u3, Wd3, _ = command(x3, W3, U("refh"))
        k3 = deriv(x3, u3)
        x4, W4 = xp0 + h * k3, W0 + h * Wd3
        u4, Wd4, _ = command(x4, W4, U("ref1"))
        k4 = deriv(x4, u4)
        xp1 = xp0 + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        W1 = W0 + h / 6 * (Wd1 + 2 * Wd2 + 2 * Wd3 + Wd4) if lay.p else W0
        u_avg, u_first = (u1 + 2 * u2 + 2 * u3 + u4) / 6, u1
        hold_next = []

    if plan.antiwindup:  # the projection's discrete guard: W1 back onto the ball (RK4's O(h^2) drift)
        W1 = AW.onto_ball(W1, Cc("antiwindup"))
    new = ca.vertcat(xp1, W1)
    bad = ca.logic_not(ca.mmax(ca.fabs(new)) <= DIVERGENCE_LIMIT)  # also true for NaN
    new = ca.if_else(bad, ca.DM.nan(new.shape[0], 1), new)
    x_next = ca.vertcat(new, *hold_next)

    # outputs at the start of the step
    q_true = plant.coordinates(xp0, pinfo)
    if plant.kind == "kinematic":
        nu_true = u_first
        tau_out = ca.SX.zeros(2)
    else:
        nu_true = plant.velocities(xp0, pinfo, p_true, cache=cache)
        tau_out = u_avg
    y = [q_true, nu_true, W0, tau_out, vc_out]
    if plan.lyapunov:
        taud0 = levels * ca.sign(nu_true)
        ly = F.symbolic(plan.controller_model, "lyapunov", cache)(
            q=_coords(q_true, cinfo.nq), nu=nu_true, W=W0, ref=U("ref0"), params=p_true_ctrl, gains=gains,
            switches=switches, taud=taud0)
        y += [ly[name] for name in plan.lyapunov]
    if plan.plant == "full":
        y.append(ca.norm_2(plant.constraint(xp0, pinfo, p_true, cache)))
    outs = ca.cse([x_next, c, ca.vertcat(*y)])
    return ca.Function(plan.name, [x, c, u], outs, ["x", "c", "u"], ["x_next", "c_next", "y"])


# --------------------------------------------------------------------------- runs

#: Steps per compiled block: an inner ``mapaccum`` of ``CHUNK_INNER`` steps, ten of them
#: per block (see :func:`build_chunk`).
CHUNK_INNER = 100
CHUNK = 10 * CHUNK_INNER


def build_chunk(step: ca.Function, inner: int = CHUNK_INNER, outer: int = CHUNK // CHUNK_INNER) -> ca.Function:
    """``block(x[nx], c[nc], U[nu x k]) -> (x_k, c, Y[ny x k])`` with ``k = inner * outer``
    steps of ``step``; generated and compiled as one C function with the step.

    Inside, the constants are repeated ``inner`` times for an inner ``mapaccum`` (a
    copy of ``nc`` numbers per step, instead of carrying them as an accumulator that
    ``mapaccum`` would stack and copy at every level of its nesting), and ``outer``
    inner blocks are chained by a second ``mapaccum`` that carries ``c`` once per
    inner block."""
    nx, nc, nu = step.size1_in(0), step.size1_in(1), step.size1_in(2)
    xs, cs, us = ca.SX.sym("x", nx), ca.SX.sym("c", nc), ca.SX.sym("u", nu)
    x_next, _, y = step(xs, cs, us)
    body = ca.Function(f"{step.name()}_body", [xs, cs, us], [x_next, y], ["x", "c", "u"], ["x_next", "y"])
    acc = body.mapaccum(f"{step.name()}_acc", inner, [0], [0], {"base": 10})
    x = ca.MX.sym("x", nx)
    c = ca.MX.sym("c", nc)
    U = ca.MX.sym("U", nu, inner)
    X, Y = acc(x, ca.repmat(c, 1, inner), U)
    part = ca.Function(f"{step.name()}_k{inner}", [x, c, U], [X[:, -1], c, Y], ["x", "c", "U"],
                       ["x_next", "c_next", "Y"])
    chain = part.mapaccum(f"{step.name()}_chain", outer, [0, 1], [0, 1], {"base": outer})
    U2 = ca.MX.sym("U", nu, inner * outer)
    Xb, _, Yb = chain(x, c, U2)
    return ca.Function(f"{step.name()}_k{inner * outer}", [x, c, U2], [Xb[:, -1], c, Yb], ["x", "c", "U"],
                       ["x_next", "c_next", "Y"])


@functools.lru_cache(maxsize=64)
def run_function(chunk: ca.Function, n_chunks: int) -> ca.Function:
    """``run(x0[nx], c[nc], U[nu x k n]) -> Y[ny x k n]``: ``n_chunks`` compiled blocks in one
    call.  The few block calls are unrolled (``base = -1``): building CasADi's nested
    ``mapaccum`` over an External takes seconds for a few hundred calls, unrolling
    milliseconds."""
    acc = chunk.mapaccum(f"{chunk.name()}_acc", n_chunks, [0, 1], [0, 1], {"base": -1})
    k = chunk.size2_in(2)
    x0 = ca.MX.sym("x0", chunk.size1_in(0))
    c = ca.MX.sym("c", chunk.size1_in(1))
    U = ca.MX.sym("U", chunk.size1_in(2), k * n_chunks)
    _, _, Y = acc(x0, c, U)
    return ca.Function(f"{chunk.name()}_run{n_chunks}", [x0, c, U], [Y], ["x0", "c", "U"], ["Y"])


@functools.lru_cache(maxsize=64)
def batch_function(chunk: ca.Function, n_runs: int, threads: int = 2) -> ca.Function:
    """``batch(X[nx x n], C[nc x n], U[nu x k]) -> (X_k, C, Y[ny x k n])``: one block of ``k``
    steps for ``n`` runs sharing the stream block ``U`` (``map`` with ``reduce_in``), in
    ``threads`` parallel chunks (``n`` must be a multiple of ``threads``).

    A batch is evaluated block after block (:func:`run_batch`): a single CasADi
    function over the whole horizon would hold sparsity patterns of ``runs x steps``
    entries at every level of its construction (seconds to build, ~0.1 GB for 64 runs
    of 20 000 steps) and runs no faster."""
    if n_runs % threads:
        raise ValueError(f"n_runs = {n_runs} must be a multiple of threads = {threads}")
    if threads == 1:
        return chunk.map(f"{chunk.name()}_serial{n_runs}", "serial", n_runs, [2], [])
    inner = chunk.map(f"{chunk.name()}_serial{n_runs // threads}", "serial", n_runs // threads, [2], [])
    return inner.map(f"{chunk.name()}_thread{threads}x{n_runs // threads}", "thread", threads, [2], [])


def run_batch(chunk: ca.Function, X0: np.ndarray, C: np.ndarray, U: np.ndarray, threads: int = 2) -> np.ndarray:
    """Runs ``X0`` (n, nx) with constants ``C`` (n, nc) over the stream ``U`` (k m, nu):
    returns ``Y`` as an (m, n, k, ny) array (block, run, step in block, output): one call
    of :func:`batch_function` per block, each writing straight into ``Y`` (zero-copy
    buffers); run ``i`` is ``Y[:, i].reshape(m k, ny)``."""
    n = X0.shape[0]
    k = chunk.size2_in(2)
    m = U.shape[0] // k
    fn = batch_function(chunk, n, threads)
    ny = chunk.size1_out(2)
    Yb = np.empty((m, n, k, ny))
    X = np.ascontiguousarray(X0, dtype=float).copy()
    Xn = np.empty_like(X)
    C = np.ascontiguousarray(C, dtype=float)
    Cn = np.empty_like(C)
    U = np.ascontiguousarray(U, dtype=float)
    buf, trigger = fn.buffer()
    for j in range(m):
        block = U[j * k:(j + 1) * k]
        buf.set_arg(0, X.reshape(-1))
        buf.set_arg(1, C.reshape(-1))
        buf.set_arg(2, block.reshape(-1))
        buf.set_res(0, Xn.reshape(-1))
        buf.set_res(1, Cn.reshape(-1))
        buf.set_res(2, Yb[j].reshape(-1))
        trigger()
        if buf.ret() != 0:
            raise RuntimeError(f"{fn.name()} returned status {buf.ret()}")
        X, Xn = Xn, X
    return Yb


def call_buffered(fn: ca.Function, args: list[np.ndarray]) -> list[np.ndarray]:
    """Evaluate ``fn`` on numpy arrays without copies (``Function.buffer``).

    Each argument is read as the column-major data of the input, i.e. a C-ordered
    array of shape ``(columns, rows)``; outputs come back the same way."""
    buf, trigger = fn.buffer()
    keep = []
    for i, a in enumerate(args):
        a = np.ascontiguousarray(a, dtype=float)
        if a.size != fn.nnz_in(i):
            raise ValueError(f"{fn.name()}: input {fn.name_in(i)} needs {fn.nnz_in(i)} numbers, got {a.size}")
        keep.append(a)
        buf.set_arg(i, a.reshape(-1))
    outs = []
    for i in range(fn.n_out()):
        rows, cols = fn.size_out(i)
        o = np.empty((cols, rows))
        outs.append(o)
        buf.set_res(i, o.reshape(-1))
    trigger()
    status = buf.ret()
    if status != 0:
        raise RuntimeError(f"{fn.name()} returned status {status}")
    del keep
    return outs
