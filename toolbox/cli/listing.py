"""``python -m toolbox scenarios`` and ``python -m toolbox controllers``: what exists.

One line per entry: the name and its description (``--json`` for a machine-readable list).
"""
from __future__ import annotations

import json

HELP = "list the scenarios or the controllers, with their descriptions"


def configure(parser, name: str = "scenarios") -> None:
    parser.add_argument("--json", action="store_true", help="print a JSON list of {name, description}")
    if name == "scenarios":
        parser.add_argument("--template", metavar="NAME", default=None,
                            help="print a commented scenario file to start from (e.g. line) and exit")
        parser.add_argument("--model", default=None, metavar="MODEL",
                            help="with --template: a scenario for this robot model (path/to/robot.py:function): "
                                 "its [params] are the model's parameters with their nominal values")
        parser.add_argument("--reference", action="store_true",
                            help="print the reference of every scenario key (docs/scenario-format.md) and exit")
    parser.set_defaults(listing=name)


def _entries(kind: str) -> list[dict]:
    if kind == "controllers":
        from toolbox.model.controllers import CONTROLLERS

        return [{"name": c.name, "description": c.description} for c in CONTROLLERS.values()]
    from toolbox.model.scenario import list_scenarios, load_scenario

    out = []
    for name in list_scenarios():
        sc = load_scenario(name)
        out.append({"name": name, "description": sc.description, "T": sc.T, "dt": sc.dt,
                    "events": [[t, label] for t, label in sc.events]})
    return out


def run(args) -> int:
    kind = getattr(args, "listing", None) or args.command
    if getattr(args, "reference", False):
        from toolbox.model.scenario_keys import reference_markdown

        print(reference_markdown(), end="")
        return 0
    if getattr(args, "template", None) is not None:
        from toolbox.errors import unknown_name
        from toolbox.model.scenario import list_scenarios
        from toolbox.model.scenario_keys import template_toml

        from toolbox.errors import UsageError

        problems: list[str] = []
        model = None
        if args.template not in list_scenarios():
            problems += unknown_name("scenario", args.template, list_scenarios()).problems
        if getattr(args, "model", None) is not None:
            from toolbox.cli.models import resolve_one
            from toolbox.model.loader import is_builtin

            model = resolve_one("--model", args.model, problems)
            if model is not None and is_builtin(model):
                model = None  # a built-in model takes the scenario's own [params]
        if problems:
            raise UsageError(problems)
        print(template_toml(args.template, model=model), end="")
        return 0
    if getattr(args, "model", None) is not None:
        from toolbox.errors import UsageError

        raise UsageError("--model applies only with --template (a scenario template for that model)")
    entries = _entries(kind)
    if args.json:
        print(json.dumps(entries, indent=2))
        return 0
    width = max(len(e["name"]) for e in entries)
    for e in entries:
        print(f"{e['name']:<{width}}  {e['description']}")
    return 0
