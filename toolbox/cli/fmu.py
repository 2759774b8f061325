"""``python -m toolbox fmu``: the plant and the closed loop of a simulation as FMI 3.0 Model Exchange FMUs,
or the controller alone as an FMI 3.0 Co-Simulation FMU.

    python -m toolbox fmu --scenario circle --controller nn --out DIR [--set robust=tanh] [--set KEY=VALUE]
        [--model MODEL | --plant-model MODEL --controller-model MODEL]
    python -m toolbox fmu --controller-only --scenario line --controller nn --out DIR [--set control_period=0.01]

``--controller-only`` writes ``DIR/controller.fmu`` (the sampled controller of
``codegen --controller NAME --scenario S`` behind FMI 3 glue, :mod:`toolbox.codegen.fmu_cs`:
inputs the measured coordinates and ``v``, ``omega``, outputs the wheel torques, the weights as
internal state readable as locals, the control period as the communication step) and
``DIR/fmu.json``; the settings are ``simulate``'s (``robust = 'sign'`` by default, Coulomb
friction and payload drops are the plant's business): nothing is changed or refused but the NMPC
controllers (a solver) and measurement noise.

Writes, as one set (:class:`toolbox.core.outputs.OutputSet`: ``--out`` checked before
anything is built, other files in DIR left alone):

``DIR/plant.fmu``        the robot the simulation integrates: inputs the wheel torques
                         ``tau_r``, ``tau_l`` [N m], outputs ``pose.x``, ``pose.y``,
                         ``pose.theta``, ``speed.v``, ``speed.omega``; parameters ``m``, ``I``,
                         ``d``, ``R``, ``r`` (a user model's: its own; start values: the scenario's)
``DIR/closed_loop.fmu``  the robot with the controller in the loop and the reference inside
                         (no inputs): states the plant's and the network weights ``W1`` ...,
                         parameters the gains and physical parameters the law uses, outputs
                         the pose, speeds, torques, command and reference
``DIR/fmu.json``         what they were made from (scenario, controller, the simulator's
                         settings), every variable with its start value, each FMU's SHA-256;
                         written last

Both are built from the simulator's own pieces (:mod:`toolbox.sim.fmu`,
:mod:`toolbox.codegen.fmu`), take the options of ``simulate`` through ``--set`` (the same
keys: ``robust``, ``epsilon``, ``plant``, ``plant_params.d``, scenario overrides such as
``gains.k1`` or ``friction=null``; ``--model`` / ``--plant-model`` / ``--controller-model`` as for
``simulate``: a built-in model or a user model reference), and need a variable-step solver in the importing tool
(FMPy's CVode at rtol 1e-10 reproduces ``simulate``'s RK4 run to ~1e-8 in the pose on
line and circle).  The ``nn`` laws are exported with the ``tanh`` robust term unless
``--set robust=none``: without ``--set robust=...`` this differs from ``simulate``'s default
(``sign``), and the command says so (a ``NOTE:`` on stdout and stderr, and
``fmu.json["changed_settings"]``; empty when nothing was changed); ``robust=sign``, Coulomb friction, a zero-order hold, noise and a
payload drop are refused with the reason (exit code 2).  Needs the FMI 3 headers:
``pip install 'nhbot[fmu]'`` (FMPy ships them) or ``$NHBOT_FMI3_INCLUDE``.
"""
from __future__ import annotations

import hashlib

from toolbox.cli.args import out_argument

HELP = "export the plant and the closed loop as FMI 3.0 Model Exchange FMUs (plant.fmu, closed_loop.fmu, fmu.json)"

#: commit order: the index (fmu.json, with the FMUs' digests) last
OUTPUT_FILES = ("plant.fmu", "closed_loop.fmu", "fmu.json")
#: the FMUs by model kind (toolbox.sim.fmu.fmu_models)
FMU_FILES = {"plant": "plant.fmu", "closed_loop": "closed_loop.fmu"}


#: the one setting the command changes from simulate()'s default unless told (recorded in fmu.json)
ROBUST_CHANGE = {"setting": "robust", "simulate_default": "sign", "exported": "tanh",
                 "note": "robust = 'tanh' exported, NOT simulate()'s default 'sign' (sign(e_c) chatters in a "
                         "variable-step solver): the FMUs reproduce simulate(..., robust='tanh'); give "
                         "--set robust=tanh (or none) to choose it explicitly"}


def configure(parser) -> None:
    parser.add_argument("--scenario", required=True, metavar="NAME_OR_FILE",
                        help="a scenario name (python -m toolbox scenarios) or a TOML file")
    parser.add_argument("--controller", required=True, metavar="NAME",
                        help="a controller name (python -m toolbox controllers)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets",
                        help="a simulator option or a scenario override, as for simulate (repeatable)")
    out_argument(parser, required=True,
                 help="write plant.fmu, closed_loop.fmu and fmu.json here (other files in DIR are left alone)")
    parser.add_argument("--controller-only", action="store_true", dest="controller_only",
                        help="write the sampled controller alone as an FMI 3.0 Co-Simulation FMU (controller.fmu, "
                             "fmu.json): inputs the pose and speeds, outputs the torques, the control period as "
                             "its communication step; robust=sign and Coulomb friction are fine")
    from toolbox.cli.models import add_model_arguments

    add_model_arguments(parser)


def _variables(model) -> dict:
    def table(vs, with_start=True):
        return [{"name": v.name, **({"start": v.start} if with_start else {}), "description": v.description}
                for v in vs]

    return {"model_identifier": model.name, "stop_time": model.stop_time, "states": table(model.states),
            "parameters": table(model.parameters), "inputs": table(model.inputs),
            "outputs": table(model.outputs, with_start=False)}


#: ``--controller-only``: the controller as a Co-Simulation FMU, and its index
CONTROLLER_FILES = ("controller.fmu", "fmu.json")


def _run_controller_only(args) -> int:
    """``fmu --controller-only``: the sampled controller as an FMI 3.0 Co-Simulation FMU
    (:mod:`toolbox.codegen.fmu_cs`); the settings are make_controller's / simulate's, unchanged."""
    from toolbox.cli.args import Checks
    from toolbox.cli.models import model_options
    from toolbox.cli.simulate import parse_sets
    from toolbox.codegen.fmu import fmi3_include_dir
    from toolbox.codegen.fmu_cs import build_controller_fmu
    from toolbox.core import jsonio
    from toolbox.core.outputs import OutputSet
    from toolbox.errors import UsageError
    from toolbox.sim.deploy import controller_export
    from toolbox.sim.stepwise import OPTIONS

    checks = Checks()
    outputs = OutputSet(args.out, files=CONTROLLER_FILES)
    checks.output(outputs)
    include = None
    try:
        include = fmi3_include_dir()
    except UsageError as exc:
        checks.extend(exc)
    kwargs, overrides, bad = parse_sets(args.sets, OPTIONS)
    checks.extend(bad)
    models = model_options(args, checks.problems)
    model = models.pop("controller_model", "paper")
    for key, name in models.items():
        if key in kwargs:
            checks.add(f"--set {key}= and a model flag both name the {key.split('_')[0]}'s model: give one")
        kwargs[key] = name
    ex = None
    try:
        ex = controller_export(args.controller, scenario=args.scenario, model=model, overrides=overrides or None,
                               **kwargs)
    except UsageError as exc:
        checks.extend(exc)
    checks.done()
    assert ex is not None  # checks.done() raised otherwise
    spec = ex.spec()
    outs = ("tau_r", "tau_l") if ex.output == "torque" else ("v_cmd", "omega_cmd")
    desc = (f"controller {ex.controller!r} (scenario {ex.scenario!r}, model {ex.model!r}) sampled every "
            f"{ex.control_period!r} s")
    fmu = build_controller_fmu(spec, coordinates=ex.coordinates, output_names=outs, include_dir=include,
                               description=desc)
    doc = {"scenario": ex.scenario, "controller": ex.controller, "settings": ex.settings,
           "fmi": "3.0 Co-Simulation", "changed_settings": [],
           "control_period": ex.control_period, "dt": ex.dt, "n_steps": ex.n_steps,
           "semantics": "set the inputs at a communication point t = k dt, get the outputs (the command for them), "
                        "doStep(t, control_period) commits the step; reproduces simulate(control_period=...) around "
                        "the same plant",
           "fmus": {"controller": {"file": "controller.fmu", "sha256": hashlib.sha256(fmu.data).hexdigest(),
                                   "model_identifier": fmu.model_identifier,
                                   "instantiation_token": fmu.instantiation_token,
                                   "variables": [{"name": n, "value_reference": vr, "causality": c,
                                                  **({"start": s} if s is not None else {}), "description": d}
                                                 for n, vr, c, s, d in fmu.variables]}}}
    with outputs.staging() as stage:
        stage.write_bytes("controller.fmu", fmu.data)
        stage.write_json("fmu.json", doc, indent=2)
    n_in = sum(1 for v in fmu.variables if v[2] == "input")
    print(f"{outputs.out / 'controller.fmu'}: controller ({fmu.model_identifier}), FMI 3.0 Co-Simulation, "
          f"{n_in} inputs, {len(outs)} outputs, {ex.n_weights} weights, communication step {ex.control_period!r} s")
    print(f"{outputs.out / 'fmu.json'}: " + jsonio.dumps({"scenario": ex.scenario, "controller": ex.controller}))
    return 0


def run(args) -> int:
    import sys

    from toolbox.cli.args import Checks
    from toolbox.cli.simulate import parse_sets
    from toolbox.codegen.fmu import build_fmu, fmi3_include_dir
    from toolbox.core import jsonio
    from toolbox.core.outputs import OutputSet
    from toolbox.errors import UsageError
    from toolbox.model.controllers import get_controller
    from toolbox.sim.fmu import fmu_models
    from toolbox.sim.simulate import SIMULATE_OPTIONS

    if getattr(args, "controller_only", False):
        return _run_controller_only(args)
    checks = Checks()
    outputs = OutputSet(args.out, files=OUTPUT_FILES)
    checks.output(outputs)  # before anything is built
    include = None
    try:
        include = fmi3_include_dir()
    except UsageError as exc:
        checks.extend(exc)
    kwargs, overrides, bad = parse_sets(args.sets, SIMULATE_OPTIONS)
    checks.extend(bad)
    from toolbox.cli.models import model_options

    for key, name in model_options(args, checks.problems).items():  # --model / --plant-model / ..., as simulate
        if key in kwargs:
            checks.add(f"--set {key}= and a model flag both name the {key.split('_')[0]}'s model: give one")
        kwargs[key] = name
    models = source = None
    changed: list[dict] = []
    try:
        ctrl = get_controller(args.controller)
        if ctrl.robust and "robust" not in kwargs:
            kwargs["robust"] = "tanh"  # the smooth variant (sign is refused, see toolbox.sim.fmu)
            changed.append(ROBUST_CHANGE)
    except UsageError:
        pass  # named by fmu_models below, with every other problem
    try:  # symbolic only (no compiler): also with bad --set items, so that every problem is named at once
        models, source = fmu_models(scenario=args.scenario, controller=args.controller, overrides=overrides,
                                    **kwargs)
    except UsageError as exc:
        checks.extend(exc)
        if any("chatters" in p or "Coulomb friction" in p or "zero-order hold" in p for p in exc.problems):
            checks.add("the controller alone exports with these settings, as a sampled controller: "
                       "fmu --controller-only (an FMI 3.0 Co-Simulation FMU)")
    checks.done()
    for entry in changed:  # loudly, before the build: the export is not the run simulate() makes by default
        print(f"NOTE: {entry['note']}", file=sys.stderr)
        print(f"NOTE: {entry['note']}")
    doc = {**source.to_dict(), "fmi": "3.0 Model Exchange", "changed_settings": changed, "fmus": {},
           "solver": "a variable-step solver (e.g. FMPy CVode); FMPy's CVode at rtol 1e-10 reproduces simulate() "
                     "(RK4 at dt) to ~1e-8 in the pose on line and circle"}
    with outputs.staging() as stage:
        for kind, model in models.items():
            name = FMU_FILES[kind]
            data = build_fmu(model, include_dir=include)
            stage.write_bytes(name, data)
            doc["fmus"][kind] = {"file": name, "sha256": hashlib.sha256(data).hexdigest(), **_variables(model)}
        stage.write_json("fmu.json", doc, indent=2)
    for kind, entry in doc["fmus"].items():
        print(f"{outputs.out / entry['file']}: {kind} ({entry['model_identifier']}), "
              f"{len(entry['states'])} states, {len(entry['parameters'])} parameters, "
              f"{len(entry['inputs'])} inputs, {len(entry['outputs'])} outputs")
    print(f"{outputs.out / 'fmu.json'}: " + jsonio.dumps({"scenario": doc["scenario"],
                                                          "controller": doc["controller"]}))
    return 0
