"""The scenario file format as data: every key the validator accepts, with type, unit,
default and meaning; the generated reference ``docs/scenario-format.md`` and a template.

Which keys exist and which are required come from the validator itself
(:mod:`toolbox.model.scenario`: ``_TOP_REQUIRED``, ``_TOP_OPTIONAL``, ``_TABLES``,
``_STEP_KEYS``; :mod:`toolbox.model.references`: the keys of each reference type);
:data:`DESCRIPTIONS` adds type, unit, default and meaning.  :func:`table_rows` raises if a
key the validator accepts has no description or a description names a key the validator
does not accept, so the reference cannot drift from the validator
(``python -m toolbox scenarios --reference`` prints it; a test compares it with the
committed ``docs/scenario-format.md``).
"""
from __future__ import annotations

from typing import Mapping, NamedTuple

__all__ = ["DESCRIPTIONS", "KeyRow", "table_rows", "reference_markdown", "template_toml"]


class KeyRow(NamedTuple):
    key: str  # dotted: "params.m", "reference[line].speed"
    required: str  # "yes" | "no" | "one of" (free text from the validator)
    type: str
    unit: str
    default: str
    meaning: str


# key -> (type, unit, default, meaning); "" default = required (or: none)
DESCRIPTIONS: dict[str, tuple[str, str, str, str]] = {
    "name": ("string", "", "the file name", "the scenario's name in reports"),
    "description": ("string", "", '""', "one line shown by `scenarios` and in reports"),
    "T": ("number > 0", "s", "", "final time; the run has N = round(T/dt) steps"),
    "dt": ("number > 0", "s", "", "integration step (fixed-step RK4)"),
    "torque_limit": ("number > 0", "N m", "none", "saturation of each wheel torque"),
    "reference": ("table", "", "", "the reference path: `type` and its keys (below)"),
    "initial": ("table", "", "", "the robot's initial state"),
    "initial.x": ("number", "m", "", "initial x of the pose point"),
    "initial.y": ("number", "m", "", "initial y of the pose point"),
    "initial.theta": ("number", "rad", "", "initial heading"),
    "initial.v": ("number", "m/s", "0", "initial forward speed"),
    "initial.omega": ("number", "rad/s", "0", "initial heading rate"),
    "params": ("table", "", "", "physical parameters of the robot model run (a user model: its own names, "
                                "each one of the model's parameters; m, I, R, r, d: the built-in models')"),
    "params.m": ("number > 0", "kg", "", "mass (the built-in models)"),
    "params.I": ("number > 0", "kg m^2", "", "yaw inertia (about the pose point for `paper`, about the mass "
                                             "centre for `com`)"),
    "params.R": ("number > 0", "m", "", "half of the wheel track"),
    "params.r": ("number > 0", "m", "", "wheel radius"),
    "params.d": ("number", "m", "0", "offset between the pose point and the wheel axle"),
    "gains": ("table", "", "", "controller gains"),
    "gains.k1": ("number > 0", "", "", "Kanayama gain on e1"),
    "gains.k2": ("number > 0", "", "", "Kanayama gain on e2"),
    "gains.k3": ("number > 0", "", "", "Kanayama gain on sin e3"),
    "gains.K4": ("2 numbers > 0", "", "", "velocity-error gain K4 = diag(K4)"),
    "gains.kd": ("2 numbers >= 0", "N m", "", "robust-term gain k_d (0 switches it off)"),
    "gains.Gamma": ("numbers >= 0", "", "", "learning rates, one per network weight (equal entries broadcast "
                                            "to the model's weight count)"),
    "gains.W0": ("numbers", "", "", "initial network weights (as many as Gamma)"),
    "friction": ("table", "", "none", "Coulomb friction (39), reduced torques f sgn(nu)"),
    "friction.f1": ("number", "N m", "", "friction level on v"),
    "friction.f2": ("number", "N m", "", "friction level on omega"),
    "friction.step": ("table", "", "none", "a step change of the friction"),
    "friction.step.time": ("number", "s", "", "when the step happens (rounded to a step boundary)"),
    "friction.step.value": ("number", "N m", "", "friction added from `time` on"),
    "payload": ("table", "", "none", "a payload drop: new m and I from `time` on"),
    "payload.time": ("number", "s", "", "when (rounded to a step boundary)"),
    "payload.m": ("number > 0", "kg", "", "mass after the drop"),
    "payload.I": ("number > 0", "kg m^2", "", "yaw inertia after the drop"),
    "noise": ("table", "", "none", "measurement noise on the state the controller sees"),
    "noise.std_pose": ("number >= 0", "m, rad", "0", "standard deviation of the pose noise"),
    "noise.std_velocity": ("number >= 0", "m/s, rad/s", "0", "standard deviation of the velocity noise"),
    "noise.seed": ("integer >= 0", "", "0", "random seed"),
    "fierro_lewis": ("table", "", "defaults below", "settings of the `fierro-lewis` controller (Fierro & Lewis "
                                                    "1998; read by it only; K4, k1..k3 are `gains`')"),
    "fierro_lewis.n_h": ("integer 1..64", "", "10", "hidden units (structural: each n_h is its own compiled step)"),
    "fierro_lewis.F": ("number > 0 or n_h numbers > 0", "", "10", "output-layer tuning gain F = diag(F)"),
    "fierro_lewis.G": ("number > 0 or 7 numbers > 0", "", "10", "input-layer tuning gain G = diag(G)"),
    "fierro_lewis.kappa_e": ("number >= 0", "", "0.1", "e-modification gain of the tuning laws"),
    "fierro_lewis.K_Z": ("number >= 0", "", "0.1", "robust-term gain: gamma = -K_Z (||Z||_F + Z_B) e_c"),
    "fierro_lewis.Z_B": ("number >= 0", "", "10", "bound on the ideal weights ||Z||_F <= Z_B"),
    "fierro_lewis.kappa": ("number in [0, 1]", "", "0", "kinematic cross-term cancellation: gamma also has "
                                                        "-kappa c_kin (0: the law as stated)"),
    "fierro_lewis.W0": ("number", "", "0", "initial output weights W(0) (every entry)"),
    "fierro_lewis.V0_scale": ("number >= 0", "", "1", "initial input weights V(0) uniform in [-V0_scale, V0_scale]"),
    "fierro_lewis.V0_seed": ("integer >= 0", "", "0", "seed of V(0) (numpy.random.default_rng)"),
    "nmpc": ("table", "", "defaults below", "settings of the `nmpc`, `nmpc-rti`, `nmpc-oracle` controllers "
                                            "(read by them only; toolbox.model.nmpc_settings)"),
    "nmpc.N": ("integer 1..1000", "", "20", "prediction horizon in control periods"),
    "nmpc.control_period": ("number > 0", "s", "0.05", "control period Tc (a multiple of dt; the "
                                                       "`control_period` option overrides it)"),
    "nmpc.substeps": ("integer 1..100", "", "1", "RK4 sub-steps per control period in the prediction model"),
    "nmpc.q_position": ("number >= 0", "m^-2", "10", "weight on the position error |p - p_r|^2"),
    "nmpc.q_heading": ("number >= 0", "", "1", "weight on 2 (1 - cos(theta - theta_r))"),
    "nmpc.q_speed": ("2 numbers >= 0", "", "[1, 1]", "weights on (v - v_r)^2, (omega - omega_r)^2"),
    "nmpc.r_torque": ("number >= 0", "(N m)^-2", "0.01", "weight on the wheel torques |tau|^2"),
    "nmpc.terminal_weight": ("number >= 0", "", "10", "terminal cost = terminal_weight x the stage's state terms"),
    "nmpc.solver": ("string", "", '"fatrop"', "NLP solver of nmpc / nmpc-oracle: fatrop (IPOPT if it cannot "
                                              "be built) | ipopt"),
    "nmpc.max_iter": ("integer 1..10000", "", "100", "NLP iterations per solve (nmpc-rti: one SQP step)"),
    "nmpc.tol": ("number > 0", "", "1e-6", "NLP tolerance"),
    "nmpc.torque_bound": ("number > 0", "N m", "5", "|wheel torque| bound of the OCP when there is no "
                                                    "torque_limit (else the limit is the bound)"),
    "contact": ("table", "", "defaults below", "settings of the MuJoCo contact plant (`plant = \"mujoco\"`; read by it "
                                               "only; toolbox.model.contact_settings)"),
    "contact.mu": ("number >= 0", "", "1", "sliding friction coefficient wheel/floor"),
    "contact.substeps": ("integer 1..1000", "", "2", "MuJoCo steps per scenario step (MuJoCo's timestep = dt / substeps)"),
    "contact.solref": ("2 numbers > 0", "s, -", "[4 dt / substeps, 1]", "MuJoCo contact solref: time constant (>= 2 MuJoCo "
                                                             "steps), damping ratio"),
    "contact.solimp": ("3 numbers", "-, -, m", "[0.95, 0.99, 0.001]", "MuJoCo contact solimp: 0 < dmin <= dmax < 1, "
                                                                      "width > 0"),
    "contact.cone": ("string", "", '"elliptic"', "MuJoCo friction cone: elliptic | pyramidal"),
    "contact.noslip_iterations": ("integer 0..1000", "", "0", "MuJoCo's noslip solver iterations"),
    "contact.wheel_mass": ("number > 0", "kg", "0.2", "mass of each wheel, taken from the chassis (the robot's "
                                                      "totals stay the model's)"),
    "contact.wheel_inertia": ("number > 0", "kg m^2", "0.005 m r^2", "spin inertia of each wheel where the model has none "
                                                              "(`paper`, `com`)"),
    "contact.casters": ("list of [x, y]", "m", "[[R, 0], [-R, 0]]", "caster sphere centres in the robot frame from "
                                                                     "the axle midpoint (frictionless); [] = default"),
    "contact.caster_radius": ("number > 0", "m", "0.02", "caster sphere radius"),
    "contact.caster_gap": ("number >= 0", "m", "0", "height of the casters above the floor at rest"),
    "contact.motor_torque_limit": ("number >= 0", "N m", "0 (none)", "the motors' torque bound (actuator ctrlrange)"),
    "contact.motor_speed_limit": ("number >= 0", "rad/s", "0 (none)", "a motor gives no torque in the direction of "
                                                                       "rotation beyond this wheel speed"),
    "contact.slip_threshold": ("number > 0", "m/s", "0.01", "a wheel slips while its contact point slides faster"),
    "contact.runaway_speed": ("number >= 0", "rad/s", "0 (auto)", "a faster wheel ends the run (\"wheel runaway\"); "
                                                                  "0: 10 x the reference's largest wheel speed"),
    "contact.mu_step": ("{time, value}", "s, -", "none", "the floor's mu becomes `value` from `time` on"),
    # reference types
    "reference.type": ("string", "", "", "line | circle | ellipse | figure_eight | waypoints"),
    "reference[line].start": ("[x, y]", "m", "", "start point"),
    "reference[line].heading": ("number", "rad", "", "direction (or heading_deg)"),
    "reference[line].heading_deg": ("number", "deg", "", "direction (or heading)"),
    "reference[line].speed": ("number > 0", "m/s", "", "reference speed v_r"),
    "reference[circle].center": ("[x, y]", "m", "", "centre"),
    "reference[circle].radius": ("number > 0", "m", "", "radius"),
    "reference[circle].speed": ("number > 0", "m/s", "", "reference speed v_r"),
    "reference[circle].start": ("[x, y]", "m", "", "start point (or start_angle)"),
    "reference[circle].start_angle": ("number", "rad", "0", "start angle on the circle"),
    "reference[circle].start_angle_deg": ("number", "deg", "0", "start angle on the circle"),
    "reference[circle].ccw": ("boolean", "", "true", "counter-clockwise"),
    "reference[ellipse].a": ("number > 0", "m", "", "semi-axis along x"),
    "reference[ellipse].b": ("number > 0", "m", "", "semi-axis along y"),
    "reference[ellipse].rate": ("number > 0", "rad/s", "", "rate of the ellipse parameter"),
    "reference[ellipse].center": ("[x, y]", "m", "[0, 0]", "centre"),
    "reference[ellipse].start": ("[x, y]", "m", "", "start point (or start_angle)"),
    "reference[ellipse].start_angle": ("number", "rad", "0", "start parameter"),
    "reference[ellipse].start_angle_deg": ("number", "deg", "0", "start parameter"),
    "reference[ellipse].ccw": ("boolean", "", "true", "counter-clockwise"),
    "reference[figure_eight].a": ("number > 0", "m", "", "half width"),
    "reference[figure_eight].b": ("number > 0", "m", "", "half height"),
    "reference[figure_eight].rate": ("number > 0", "rad/s", "", "rate of the curve parameter"),
    "reference[figure_eight].center": ("[x, y]", "m", "[0, 0]", "centre"),
    "reference[figure_eight].phase": ("number", "rad", "0", "start phase"),
    "reference[figure_eight].phase_deg": ("number", "deg", "0", "start phase"),
    "reference[figure_eight].reverse": ("boolean", "", "false", "travel the other way"),
    "reference[waypoints].points": ("[[x, y], ...]", "m", "", "waypoints (a C2 cubic spline through them)"),
    "reference[waypoints].speed": ("number > 0", "m/s", "", "travel speed (or duration)"),
    "reference[waypoints].duration": ("number > 0", "s", "", "travel time of one lap (or speed)"),
    "reference[waypoints].closed": ("boolean", "", "false", "a closed loop (periodic spline)"),
}


def _validator_keys() -> dict[str, str]:
    """``{dotted key: required?}`` from the validator's own tables."""
    from toolbox.model import references as refs
    from toolbox.model import scenario as sc

    out: dict[str, str] = {}
    for k in sc._TOP_REQUIRED:
        out[k] = "yes"
    for k in sc._TOP_OPTIONAL:
        out[k] = "no"
    for table, (req, opt) in sc._TABLES.items():
        for k in req:  # the paper robot's m, I, R, r: required by the built-in models only
            out[f"{table}.{k}"] = "built-in models" if table == "params" else "yes"
        for k in opt:
            out[f"{table}.{k}"] = "no"
    for k in sc._STEP_KEYS:
        out[f"friction.step.{k}"] = "yes"
    out["reference.type"] = "yes"
    for kind, names in refs._SPEC_KEYS.items():
        for k in sorted(names):
            out[f"reference[{kind}].{k}"] = "see meaning"
    return out


def table_rows() -> list[KeyRow]:
    """One row per key the validator accepts (its order), with its description; raises
    ``RuntimeError`` (a bug of this module, not bad input) if the two disagree."""
    keys = _validator_keys()
    missing = sorted(set(keys) - set(DESCRIPTIONS))
    extra = sorted(set(DESCRIPTIONS) - set(keys))
    if missing or extra:
        raise RuntimeError(f"scenario key table out of date: undocumented {missing}, not accepted {extra}")
    return [KeyRow(k, keys[k], *DESCRIPTIONS[k]) for k in keys]


def reference_markdown() -> str:
    """``docs/scenario-format.md`` (generated: ``python -m toolbox scenarios --reference``)."""
    lines = [
        "# Scenario files: every key",
        "",
        "<!-- GENERATED by `python -m toolbox scenarios --reference > docs/scenario-format.md` from the",
        "     validator (toolbox/model/scenario.py, toolbox/model/scenario_keys.py); do not edit by hand. -->",
        "",
        "A scenario is a TOML file (`python -m toolbox scenarios --template line > my.toml` writes a",
        "commented one to start from).  Unknown keys, missing required keys, wrong types and impossible",
        "values are all reported at once (exit code 2).  A scenario never names a robot model: Python",
        "model files are given on the command line (`--model path/to/robot.py:robot`), so a shared",
        "scenario file cannot run code.",
        "",
        "Parameter values of the robot model run, one rule for every command: the model file's",
        "nominal values, overridden by `[params]`, overridden by `--set params.NAME=VALUE`.  The",
        "built-in models (`paper`, `com`, `paper-wheels`) require `m, I, R, r` (`d` defaults to 0).",
        "A user model takes only its own parameters: every name in `[params]` must be one of them",
        "(an error lists them; `m, I, R, r, d` are accepted only when a built-in model is run), and",
        "a built-in scenario's own `[params]` (the paper's robot's) never reach it: its wheel radius",
        "and half-track stay its own unless you set them.  `python -m toolbox scenarios --template",
        "line --model FILE:robot` writes a scenario whose `[params]` are the model's, with its nominal",
        "values.  Masses and inertias of a user model must be > 0.",
        "",
        "| key | required | type | unit | default | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for row in table_rows():
        lines.append("| `" + row.key + "` | " + " | ".join(
            (row.required, row.type, row.unit, row.default or "-", row.meaning)) + " |")
    lines += ["", "`reference[TYPE].KEY`: the keys of the reference table when `type = \"TYPE\"`; which of",
              "them are required is stated in the meaning (e.g. `speed` or `duration`).", ""]
    lines += PLAUSIBILITY_SECTION
    lines += CONTACT_SECTION
    return "\n".join(lines)


#: the "Plausibility checks" section of docs/scenario-format.md (the rules of toolbox.model.plausibility)
PLAUSIBILITY_SECTION = [
    "## Plausibility checks",
    "",
    "Legal numbers that are almost certainly wrong.  Each rule is a closed form of the scenario's own",
    "numbers (IEEE `+ * / sqrt` and comparisons, never a computed trajectory; only the largest speed of",
    "an ellipse or figure eight is sampled through sin/cos, whose last bit may differ between CPUs:",
    "~1e-16 relative on λ), applied when a scenario is read or changed (`--set`, overrides) and to",
    "every campaign sample (`toolbox/model/plausibility.py`).  An *error* is reported with every other",
    "problem (exit code 2); a *warning* is printed by `simulate` (`warning: ...` on stderr) and recorded",
    "in `Scenario.warnings`, in the run's `settings[\"warnings\"]` and so in `metrics.json`.",
    "",
    "| rule | threshold | kind | why |",
    "|---|---|---|---|",
    "| an angle in a radian key (`initial.theta`, `reference.heading`, `reference.start_angle`, "
    "`reference.phase`) | \\|angle\\| > 2π | error | more than a full turn is not meant; degrees given in a "
    "radian key are (`theta = 90`); the message names the `_deg` key where there is one |",
    "| `dt` against the kinematic loop's fastest time constant 1/λ | dt·λ > 1 | error | the step is longer "
    "than the fastest mode's time constant: RK4's amplification on it is off by > 2 % per step, unstable "
    "beyond dt·λ = 2.785; no result of such a run describes the controller |",
    "| the same | dt·λ > 0.5 | warning | the fastest mode is integrated coarsely: RK4's relative error per "
    "step on it is 4e-4 at dt·λ = 0.5, 2e-2 at 1 (the message gives it, and the dt that resolves the mode, "
    "dt·λ ≤ 0.1) |",
    "| `dt` against the velocity loop's fastest time constant 1/λ | dt·λ > 0.5 | warning (also above 1; "
    "above 2.785 it says the run may diverge) | an estimate at the plant's parameters (below), which a "
    "campaign samples after its spec is checked: a diverging sample is a result there, not bad input; "
    "`dt = 1` on `line` (dt·λ = 3.6) warns and diverges |",
    "| `T` against `dt` | dt > T | error | not one step (since the format's first version) |",
    "| `T` against the control period (`control_period`, `nmpc.control_period`) | period > T | error | not "
    "one control period (checked when the run is bound to its controller) |",
    "",
    "λ [1/s] is the fastest rate of the closed loop linearised about the reference, from the gains:",
    "",
    "* the kinematic loop (21) at ω_r = 0 (closed forms in `toolbox/design/gains.py`): the pole k1 and",
    "  the roots of s² + v_r (k3 + d k2) s + k2 v_r² (their exact magnitudes), with v_r the",
    "  reference's largest speed (its `speed`; ellipse and figure eight: the maximum over one lap,",
    "  1025 samples).  Checked with the scenario itself (every model, every controller);",
    "* the velocity loop M̄ ė_c = −K4 e_c: K4[0]/m and K4[1]/I at the plant's parameters (`--set",
    "  plant_params.I=` counts), i.e. M̄ estimated as diag(m, I) (exact for the `paper` model at d = 0),",
    "  with the smaller mass and inertia of a payload drop.  Checked when a run is bound to its",
    "  controller, for the controllers with a velocity loop (not `ideal-kinematic`, not NMPC) on a",
    "  built-in plant model: a user model's inertia is in its own parameters (`examples/robots/",
    "  tool_point.py` ignores the format's `I`), so it is not estimated.",
    "",
    "Each loop is judged on its own (the message names the term that gives λ).  λ is an",
    "estimate, not a bound: against the exact linearisation of the whole loop",
    "(`toolbox/design/linearize.py`, paper model) the larger of the two is within a factor 2 (tested).",
    "Not counted: the robust term's slope k_d/ε (an option), friction and torque limits (they slow",
    "the loop).  The committed scenarios sit at dt·λ ≤ 0.005 (line, circle, ellipse; `study --quick`",
    "at dt = 0.01: ≤ 0.05), the committed campaigns' samples likewise.",
    "",
]


#: the prose of the ``[contact]`` table (the MuJoCo contact plant, toolbox.sim.mujoco_plant)
CONTACT_SECTION = [
    "## The contact plant: `[contact]`",
    "",
    "`simulate(..., plant=\"mujoco\")` (`--set plant=mujoco`; also `study --plant mujoco --mu 1,0.3,0.1`",
    "and a campaign's `[options] plant = \"mujoco\"`) runs the robot model in MuJoCo: a free chassis,",
    "sphere wheels of radius `r` on hinges with torque motors, frictionless casters, floor contact",
    "with Coulomb friction `contact.mu`.  Nothing enforces rolling without slip but friction.  The",
    "other plants ignore `[contact]`.  The table's keys (all optional) are listed above; notes:",
    "",
    "* the chassis' mass, mass centre and yaw inertia are set so that chassis + wheels have the",
    "  model's totals (`contact.wheel_mass` is taken from the chassis); a wheel's spin inertia is the",
    "  model's (`paper-wheels`: `I_w`), else `contact.wheel_inertia` (default 0.005 m r^2);",
    "* `contact.solref` defaults to 4 MuJoCo steps: the soft friction's creep, what separates MuJoCo",
    "  from the no-slip plant at high mu, is linear in it (measured over 10 s on the circle against",
    "  `paper-wheels` with the same torques: 8.4 mm at `substeps = 2`, 4.2 mm at 4); 2 steps chatter;",
    "* the scenario's events act on the MuJoCo model: the payload change sets the chassis' mass and",
    "  inertia, the Coulomb friction (39) with its step is a force and a torque on the chassis, and",
    "  `contact.mu_step` changes the floor's friction coefficient;",
    "* a run ends early with a reason: `wheel runaway` (a wheel faster than `contact.runaway_speed`),",
    "  `left the floor` (the chassis tilted by more than 30 degrees, or no wheel on the floor for",
    "  0.1 s), `non-finite state`; `compute_metrics` adds `slip_time`, `slip_fraction`,",
    "  `peak_slip_speed`, `peak_wheel_speed`, `min_normal_force`, `divergence_reason`.",
    "",
]


def template_toml(name: str = "line", model: str | None = None) -> str:
    """A commented scenario file to start from: the built-in scenario ``name`` as shipped
    (its comments mark every choice), headed by how to use and where the keys are documented.
    ``model`` (a resolved user model): its ``[params]`` are the model's parameters with their
    nominal values (the paper's ``m, I, R, r, d`` do not apply to it)."""
    import re

    from toolbox.model.scenario import scenario_toml_text

    body = re.sub(r'^name = "[^"]*"', 'name = "my-scenario"', scenario_toml_text(name), count=1, flags=re.M)
    if model is None:
        head = ("# A scenario to start from (python -m toolbox scenarios --template {name}).\n"
                "# Every key: docs/scenario-format.md.  Run it:\n"
                "#   python -m toolbox simulate --scenario my.toml --controller nn\n"
                "# For your own model: python -m toolbox scenarios --template {name} --model FILE:robot\n\n")
        return head.format(name=name) + body
    from toolbox.model import loader

    m = loader.load_model(model)
    body = with_model_params(body, model)
    body = body.replace("# choice: the paper prints Gamma = I_2, but there are 3 weights; we use I_3",
                        "# equal entries broadcast to the model's weight count")
    body = body.replace("# choice: the paper states no initial weights; no prior knowledge",
                        "# equal entries broadcast to the model's weight count")
    head = (f"# A scenario for model {m.name!r} (python -m toolbox scenarios --template {name} --model ...).\n"
            "# Every key: docs/scenario-format.md.  Run it:\n"
            "#   python -m toolbox simulate --scenario my.toml --controller nn --model FILE:robot\n\n")
    return head + body


def with_model_params(text: str, model: str, values: Mapping[str, float] | None = None) -> str:
    """``text`` (a scenario file's) with its ``[params]`` table replaced by the parameters of the
    resolved user model ``model``: ``values`` (default: its nominal values), each one a line."""
    import re

    from toolbox.model import loader
    from toolbox.model.params import template_params

    m = loader.load_model(model)
    head = "the values of this run" if values is not None else "its nominal values; --set params.NAME="
    rows = [f"[params]   # the parameters of model {m.name!r} ({head})"]
    for key, value, note in template_params(model):
        value = values.get(key, value) if values is not None else value
        val = repr(float(value)) if value is not None else "nan  # NO NOMINAL VALUE: give one"
        rows.append(f"{key} = {val}" + (f"   # {note}" if note and value is not None else ""))
    block = "\n".join(rows) + "\n"
    out, n = re.subn(r"^\[params\][^\n]*\n(?:(?!\[).*\n)*?(?=\n|\[|\Z)", lambda _m: block, text, count=1,
                     flags=re.M)
    if n != 1:  # a file without a [params] table: the model's table is added at the end
        out = text.rstrip("\n") + "\n\n" + block
    return out
