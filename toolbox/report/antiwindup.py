"""Markdown of the windup comparison (:func:`toolbox.studies.antiwindup.windup_comparison`)."""
from __future__ import annotations

__all__ = ["windup_section"]


def _num(x, digits: int = 4) -> str:
    return "n/a" if x is None else f"{x:.{digits}g}"


def windup_section(comparison: dict, *, heading: str = "## Learning-law windup and its remedies") -> list[str]:
    """The comparison as a section of lines (heading, setting, table, verdicts)."""
    s = comparison["setting"]
    over = ", ".join(f"`{k} = {v}`" for k, v in s["overrides"].items())
    lines = [heading, "",
             f"`{s['controller']}` on scenario `{s['scenario']}` with `torque_limit = {s['torque_limit']}` and {over}; "
             f"projection bound W_max = {s['projection_bound']} (options `freeze_when_saturated`, "
             "`projection_bound`; toolbox.sim.antiwindup).", "",
             "| variant | |W - W(0)| at T/4 | at T/2 | at T | max | saturated steps | position error at T | "
             "diverged |",
             "|---|---|---|---|---|---|---|---|"]
    for r in comparison["rows"]:
        lines.append(f"| {r['variant']} | {_num(r['W_excursion_quarter'])} | {_num(r['W_excursion_half'])} | "
                     f"{_num(r['W_excursion_end'])} | {_num(r['W_excursion_max'])} | "
                     f"{100 * r['saturated_fraction']:.0f} % | {_num(r['position_error_end'])} m | "
                     f"{'no' if r['success'] else 'yes: ' + r['message']} |")
    lines += ["", f"- the plain law winds up: {'yes' if comparison['plain_winds_up'] else 'no'}; "
                  f"the remedies keep the weights bounded: {'yes' if comparison['remedies_bounded'] else 'no'}.",
              f"- {comparison['note']}.", ""]
    return lines
