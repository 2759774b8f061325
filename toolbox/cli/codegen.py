"""``python -m toolbox codegen --controller nn --out DIR``: the control law as standalone C.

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
    parser.add_argument("--robust", default="sign", choices=("sign", "tanh", "none"),
                        help="robust term whose switches the README lists (nn, nn-printed)")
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
    files["README.txt"] = _readme(fn, ctrl, F.model_info(model), args.robust, n_h)
    c_path, h_path, readme = outputs.write(files)
    print(f"wrote {c_path}, {h_path}, {readme} ({fn.name()}: {fn.n_instructions()} instructions)")
    return 0
