"""``python -m toolbox codegen --controller nn --out DIR``: the control law as standalone C;
``--scenario S``: the complete sampled controller.

    python -m toolbox codegen --controller nn --scenario line --out DIR [--set control_period=0.01]
        [--set KEY=VALUE] [--robust sign|tanh|none] [--basename NAME]

With ``--scenario``, writes ``DIR/<name>_controller.c/.h`` (``<name>``: the controller with ``_``
for ``-``, or ``--basename``): a state struct, ``<name>_init``, ``<name>_step(&s, t, q, nu,
tau_out)``, the law with its constants (gains, parameters, torque limit), the initial weights,
the weight integrator with the step-wise controller's hold rule and the scenario's reference as a
table of its grid samples (:mod:`toolbox.codegen.controller_c`; no allocation, no CasADi at run
time), plus ``<name>_plant.c/.h`` and ``main.c``: the closed loop around the simulation's plant,
printing the IAE that ``simulate(..., control_period=...)`` + ``compute_metrics`` give (bit for
bit in the pose).  ``--set`` takes the options of :func:`toolbox.make_controller`
(``control_period``, ``epsilon``, ``W0``, ``torque_limit`` ...) and scenario overrides.  The
NMPC controllers are refused (a solver: see below), and so is measurement noise.

Without ``--scenario``: the stateless law.

Writes ``DIR/<basename>.c`` and ``DIR/<basename>.h`` (plain C from CasADi; compiles
with ``gcc -c``, links with ``-lm``; no CasADi needed) and ``DIR/README.txt`` with the
vector layouts, as one set (:class:`toolbox.core.outputs.OutputSet`: ``--out`` checked
first, other files in DIR left alone).  The exported function ``<model>_<controller>_law`` maps

    q (nq), nu (2), W (p), ref (7), gains (7 + p), switches (5), params (npar)
        -> tau (2 wheel torques, or the velocity command for ideal-kinematic),
           Wdot (p), vc (2)

-- the same law the simulator inlines in its step (:meth:`toolbox.model.controllers.Controller.law`).
``fierro-lewis`` has its own weights and a ``settings`` input instead of ``switches``::

    q, nu, W (9 n_h: W row-major (n_h x 2), then V row-major (7 x n_h)), ref, gains,
    settings ([K_Z, Z_B, kappa_e, kappa, F_1..F_n_h, G_1..G_7]), params -> tau, Wdot (9 n_h), vc

with ``n_h`` from ``--n-h`` (default 10, structural: it is in the generated code).
"""
from __future__ import annotations

from toolbox.cli.args import out_argument

HELP = "write the control law of a controller as standalone C (.c, .h) with a README of its layouts"


def configure(parser) -> None:
    parser.add_argument("--controller", required=True, metavar="NAME", help="controller name (default model: paper)")
    parser.add_argument("--model", default="paper", metavar="MODEL",
                        help="controller model: a built-in name or module:function / path/to/robot.py:function "
                             "(default: paper)")
    out_argument(parser, required=True, help="output directory (only the three files are created or replaced)")
    parser.add_argument("--basename", default=None, metavar="NAME",
                        help="file stem (default: <model>_<controller>_law)")
    parser.add_argument("--robust", default=None, choices=("sign", "tanh", "none"),
                        help="robust term: the switches the README lists (nn, nn-printed; default sign); with "
                             "--scenario the robust term compiled into the controller (default: simulate's, sign)")
    parser.add_argument("--scenario", default=None, metavar="NAME_OR_FILE",
                        help="write the complete sampled controller for this scenario (state struct, init, step, "
                             "weights, reference table) and an example main.c around the simulation's plant")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets",
                        help="with --scenario: a controller option (control_period, epsilon, W0, ...) or a scenario "
                             "override, as for simulate (repeatable)")
    parser.add_argument("--n-h", type=int, default=None, metavar="N", dest="n_h",
                        help="hidden units of fierro-lewis (default: its default, 10)")


def law_function(controller_name: str, model: str = "paper", cache=None, n_h: int | None = None):
    """The SX Function ``<model>_<controller>_law`` (see the module docstring; ``n_h``: the
    hidden units of fierro-lewis, default its default)."""
    import casadi as ca

    from toolbox.codegen import functions as F
    from toolbox.model import fierro_lewis as FLS
    from toolbox.model.controllers import Signals, get_controller

    ctrl = get_controller(controller_name)
    info = F.model_info(model, cache)
    fl = ctrl.family == "fierro_lewis"
    n_h = FLS.DEFAULTS["n_h"] if n_h is None else n_h
    p = FLS.n_weights(n_h) if fl else info.n_weights
    sym = {"q": ca.SX.sym("q", info.nq), "nu": ca.SX.sym("nu", 2), "W": ca.SX.sym("W", p),
           "ref": ca.SX.sym("ref", len(F.REFERENCE_NAMES)), "gains": ca.SX.sym("gains", info.n_gains),
           "switches": ca.SX.sym("switches", len(F.SWITCH_NAMES)), "params": ca.SX.sym("params", info.n_params)}
    if fl:  # settings instead of switches (in the order of the other layouts: before params)
        sym = {k: v for k, v in sym.items() if k not in ("switches", "params")}
        sym["settings"] = ca.SX.sym("settings", FLS.n_settings(n_h))
        sym["params"] = ca.SX.sym("params", info.n_params)
    switches = sym.get("switches", ca.SX.sym("switches", len(F.SWITCH_NAMES)))  # fierro-lewis: not read
    cmd = ctrl.law(model, Signals(sym["q"], sym["nu"], sym["W"], sym["ref"], sym["gains"], switches, sym["params"],
                                  sym.get("settings")), cache)
    Wdot = cmd.Wdot if cmd.Wdot.numel() else ca.SX.zeros(p)
    name = f"{F._ident(model)}_{controller_name.replace('-', '_')}_law"
    names = list(sym)
    return ca.Function(name, [sym[n] for n in names], [cmd.u, Wdot, cmd.vc], names,
                       ["tau" if ctrl.output == "torque" else "nu_cmd", "Wdot", "vc"])


def _readme(fn, ctrl, info, robust, n_h: int | None = None) -> str:
    from toolbox.codegen import functions as F

    if ctrl.family == "fierro_lewis":
        return _readme_fierro_lewis(fn, ctrl, info, n_h)
    sw = ctrl.switches(robust if ctrl.robust else "none", 0.05)
    lines = [
        f"{fn.name()}: the control law of controller {ctrl.name!r} on model {info.model!r}.",
        f"  {ctrl.description}",
        "",
        "Inputs (column vectors of doubles):",
        f"  q        {list(info.coordinates)}  (measured)",
        "  nu       ['v', 'omega']  (measured)",
        f"  W        {list(info.weights)}  (estimates of {list(info.phi)})",
        f"  ref      {list(F.REFERENCE_NAMES)}",
        f"  gains    {list(info.gains)}",
        f"  switches {list(F.SWITCH_NAMES)}; for this controller: {list(sw[:4])} + [epsilon]",
        f"  params   {list(info.parameters)}",
        "Outputs:",
        f"  {fn.name_out(0)}      wheel torques [tau_r, tau_l]" if ctrl.output == "torque"
        else f"  {fn.name_out(0)}   velocity command [v, omega]",
        "  Wdot     weight rates (zeros without a learning law)",
        "  vc       the velocity command v_c of (21)",
        "",
        "Build: gcc -c <basename>.c; link with -lm.  See the header for the calling convention.",
    ]
    return "\n".join(lines) + "\n"


def _readme_fierro_lewis(fn, ctrl, info, n_h: int | None) -> str:
    from toolbox.codegen import functions as F
    from toolbox.model import fierro_lewis as FLS

    n_h = FLS.DEFAULTS["n_h"] if n_h is None else n_h
    lines = [
        f"{fn.name()}: the control law of controller {ctrl.name!r} on model {info.model!r}, n_h = {n_h}.",
        f"  {ctrl.description}",
        "",
        "Inputs (column vectors of doubles):",
        f"  q        {list(info.coordinates)}  (measured)",
        "  nu       ['v', 'omega']  (measured)",
        f"  W        {FLS.n_weights(n_h)} weights: W_i_j (i = 1..{n_h}, j = 1..2) row-major, then V_i_j "
        f"(i = 1..{FLS.N_IN}, j = 1..{n_h}) row-major",
        f"  ref      {list(F.REFERENCE_NAMES)}",
        f"  gains    {list(info.gains)}  (k1..k3 of v_c, k4 = K4; kd and gamma unused)",
        f"  settings {list(FLS.SETTING_NAMES)} + F_1..F_{n_h} + G_1..G_{FLS.N_IN}",
        f"  params   {list(info.parameters)}",
        "Outputs:",
        f"  {fn.name_out(0)}      wheel torques [tau_r, tau_l]",
        "  Wdot     weight rates (same layout as W)",
        "  vc       the velocity command v_c of (21)",
        "",
        "Build: gcc -c <basename>.c; link with -lm.  See the header for the calling convention.",
    ]
    return "\n".join(lines) + "\n"


def _controller_readme(ex, files) -> str:
    n = ex.name
    sw = ", ".join(f"{k} = {ex.settings[k]!r}" for k in ("robust", "epsilon", "torque_limit") if k in ex.settings)
    return "\n".join([
        f"{n}: controller {ex.controller!r} on model {ex.model!r} for scenario {ex.scenario!r}, sampled every "
        f"{ex.control_period!r} s (dt = {ex.dt!r} s, {ex.n_steps} steps, {ex.n_weights} weights; {sw}).",
        "",
        f"  {n}_controller.h/.c  the controller: {n}_state, {n}_init(&s), {n}_step(&s, t, q, nu, tau_out)",
        "                        (see the header), the law, its constants, W0 and the reference table",
        f"  {n}_plant.h/.c       the simulation's plant (RK4 step of dt, command held), for main.c only",
        "  main.c               the closed loop from the scenario's initial state; prints iae_position",
        "                        and final_position_error as `python -m toolbox simulate` computes them",
        "",
        f"Build: gcc -std=c99 -Wall -Werror -O2 main.c {n}_controller.c {n}_plant.c -lm -o {n}",
        "(-std=c99: no FMA contraction; with a GNU mode or another compiler add -ffp-contract=off).",
        f"The run reproduces simulate(scenario, controller, control_period={ex.control_period!r}) bit for bit "
        "in the pose (the same expressions, constants and reference samples).",
        "Files: " + ", ".join(sorted(files)),
    ]) + "\n"


def _run_controller(args, checks, model) -> int:
    """``--scenario``: the complete sampled controller (toolbox.sim.deploy, toolbox.codegen.controller_c)."""
    from toolbox.cli.simulate import parse_sets
    from toolbox.codegen.controller_c import controller_sources
    from toolbox.core.outputs import OutputSet
    from toolbox.errors import UsageError
    from toolbox.model.controllers import CONTROLLERS
    from toolbox.sim.deploy import controller_export
    from toolbox.sim.stepwise import OPTIONS

    kwargs, overrides, bad = parse_sets(args.sets, OPTIONS)
    checks.extend(bad)
    if args.robust is not None:
        if "robust" in kwargs:
            checks.add("--robust and --set robust= both name the robust term: give one")
        kwargs["robust"] = args.robust
    if getattr(args, "n_h", None) is not None:
        checks.add("--n-h applies to the law alone (without --scenario); with --scenario the hidden units are the "
                   "scenario's: --set fierro_lewis.n_h=N")
    stem = args.basename or args.controller.replace("-", "_")
    names = (f"{stem}_controller.c", f"{stem}_controller.h", f"{stem}_plant.c", f"{stem}_plant.h", "main.c",
             "README.txt")
    outputs = OutputSet(args.out, files=names)
    checks.output(outputs)
    ex = None
    if args.controller in CONTROLLERS:  # else already named
        try:
            ex = controller_export(args.controller, scenario=args.scenario, model=model or "paper", name=stem,
                                   overrides=overrides or None, **kwargs)
        except UsageError as exc:
            checks.extend(exc)
    checks.done()
    assert ex is not None  # checks.done() raised otherwise
    files: dict[str, str | bytes] = {**controller_sources(ex.spec())}
    files["README.txt"] = _controller_readme(ex, files)
    paths = outputs.write(files)
    print(f"wrote {', '.join(str(p) for p in paths)} ({ex.controller} on {ex.scenario}: {ex.n_steps} steps, "
          f"control period {ex.control_period!r} s, {ex.n_weights} weights)")
    return 0


def run(args) -> int:
    import sys

    from toolbox.cli.args import Checks
    from toolbox.codegen import functions as F
    from toolbox.codegen.standalone import standalone_sources
    from toolbox.core.outputs import OutputSet
    from toolbox.model.controllers import CONTROLLERS, get_controller
    from toolbox.errors import unknown_name

    checks = Checks()
    if args.controller not in CONTROLLERS:
        checks.add(str(unknown_name("controller", args.controller, CONTROLLERS)))
    from toolbox.cli.models import resolve_one

    model = resolve_one("--model", args.model, checks.problems)  # a built-in name or a model reference
    n_h = getattr(args, "n_h", None)
    if n_h is not None:
        from toolbox.model import fierro_lewis as FLS

        if args.controller in CONTROLLERS and get_controller(args.controller).family != "fierro_lewis":
            checks.add(f"--n-h applies to controller fierro-lewis only, not {args.controller!r}")
        elif not 1 <= n_h <= FLS.MAX_HIDDEN:
            checks.add(f"--n-h must be an integer in 1..{FLS.MAX_HIDDEN}, got {n_h}")
    from toolbox.core.names import MAX_IDENT, is_identifier

    if args.basename is not None and not is_identifier(args.basename):
        checks.add(f"--basename must be a C identifier of at most {MAX_IDENT} characters: an ASCII letter, then "
                   f"letters, digits and single underscores, not ending with '_' (CasADi's rule), got "
                   f"{args.basename!r}")
    if getattr(args, "scenario", None) is not None:
        return _run_controller(args, checks, model)
    if getattr(args, "sets", None):
        checks.add("--set applies with --scenario only (the law alone takes every constant as an input)")
    shown = (model or "model").split("@")[0]  # a user model's file stem: its name, not its handle
    stem = args.basename or f"{F._ident(shown)}_{args.controller.replace('-', '_')}_law"
    outputs = OutputSet(args.out, files=(f"{stem}.c", f"{stem}.h", "README.txt"))
    checks.output(outputs)
    checks.done()  # before any code is generated
    ctrl = get_controller(args.controller)
    if ctrl.engine == "solver":  # NMPC: the RTI solver, or the NLP's functions (fatrop/IPOPT do not export)
        from toolbox.design.nmpc import export_functions

        fns, text = export_functions(args.controller, model)
        c_path, h_path, readme = outputs.write({**standalone_sources(fns, stem), "README.txt": text})
        print(f"wrote {c_path}, {h_path}, {readme} ({', '.join(f.name() for f in fns)})")
        if ctrl.name != "nmpc-rti":
            print(f"note: the {ctrl.name} solver itself is not exported (fatrop/IPOPT); its NLP functions are; "
                  "nmpc-rti exports a self-contained solver", file=sys.stderr)
        return 0
    fn = law_function(args.controller, model, n_h=n_h)
    files = standalone_sources([fn], stem)
    files["README.txt"] = _readme(fn, ctrl, F.model_info(model), args.robust or "sign", n_h)
    c_path, h_path, readme = outputs.write(files)
    print(f"wrote {c_path}, {h_path}, {readme} ({fn.name()}: {fn.n_instructions()} instructions)")
    return 0
