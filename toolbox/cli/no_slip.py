"""``python -m toolbox study --plant mujoco [--mu 1,0.3,0.1]``: the no-slip plant beside the MuJoCo
contact plant per scenario and controller (:mod:`toolbox.studies.no_slip`); writes ``no-slip.md`` and
``no-slip.json`` into ``--out`` (only those).  ``--scenario`` / ``--controller`` select (default:
the three scenarios and the torque controllers without NMPC), ``--model`` the robot model (default
``paper-wheels``), ``--quick`` shortens every run to 2 s."""
from __future__ import annotations

import sys

DEFAULT_CONTROLLERS = ("nn", "nn-printed", "fierro-lewis", "computed-torque", "kinematic", "lqr-kinematic")
DEFAULT_SCENARIOS = ("line", "circle", "ellipse")
QUICK_T = 2.0


def parse_mus(text: str | None, problems: list[str]) -> list[float]:
    from toolbox.studies.no_slip import DEFAULT_MUS

    if text is None:
        return list(DEFAULT_MUS)
    out = []
    for part in str(text).split(","):
        try:
            v = float(part)
        except ValueError:
            problems.append(f"--mu {text!r}: {part!r} is not a number (give e.g. --mu 1,0.3,0.1)")
            continue
        if not (v >= 0 and v < float("inf")):
            problems.append(f"--mu {text!r}: {part!r} must be a friction coefficient >= 0")
            continue
        out.append(v)
    if not out and not problems:
        problems.append("--mu: give at least one friction coefficient")
    return out


def run(args, checks, scenarios, controllers, model) -> int:
    from toolbox.core.outputs import OutputSet
    from toolbox.report.no_slip import OUTPUT_FILES, render_markdown
    from toolbox.studies.no_slip import no_slip_study

    outputs = OutputSet(args.out, files=OUTPUT_FILES)
    checks.output(outputs)
    mus = parse_mus(args.mu, checks.problems)
    from toolbox.errors import UsageError
    from toolbox.model.controllers import CONTROLLERS
    from toolbox.model.scenario import load_scenario

    for name in scenarios or ():
        try:
            load_scenario(name)
        except UsageError as exc:
            checks.extend([f"--scenario {name}: {p}" for p in exc.problems])
    for name in controllers or ():
        if name not in CONTROLLERS:
            checks.add(f"--controller {name!r}: unknown controller; valid: {', '.join(CONTROLLERS)}")
        elif CONTROLLERS[name].output != "torque":
            checks.add(f"--controller {name!r} commands velocities; the mujoco plant is driven by wheel torques")
    checks.done()
    progress = None if args.quiet else (lambda msg: print(f"study --plant mujoco: {msg}", file=sys.stderr, flush=True))
    doc = no_slip_study(list(scenarios or DEFAULT_SCENARIOS), list(controllers or DEFAULT_CONTROLLERS), mus,
                        model=model or "paper-wheels", T=QUICK_T if args.quick else None, progress=progress)
    with outputs.staging() as stage:
        stage.write_text("no-slip.md", render_markdown(doc))
        stage.write_json("no-slip.json", doc)  # the one JSON convention, with its trailing newline
    for s, h in doc["headlines"].items():
        print(f"{s}: {h}")
    print(f"wrote {args.out}/no-slip.md, no-slip.json")
    return 0
