"""The windup comparison (:func:`toolbox.studies.antiwindup.windup_comparison`) as study-report blocks.

:func:`windup_blocks` gives the :mod:`toolbox.report.study` blocks (heading, paragraph, table,
bullets) to append to a study report; :func:`windup_section` the same as Markdown lines.
"""
from __future__ import annotations

from toolbox.report.study import Bullets, Heading, Para, Table, render_markdown

__all__ = ["windup_blocks", "windup_section"]

HEADER = ["variant", "|W - W(0)| at T/4", "at T/2", "at T", "max", "saturated steps", "position error at T",
          "diverged"]


def _num(x, digits: int = 4) -> str:
    return "n/a" if x is None else f"{x:.{digits}g}"


def windup_blocks(comparison: dict, *, level: int = 2) -> list:
    """The comparison as blocks: a heading of ``level``, the setting, the table, the verdicts."""
    s = comparison["setting"]
    over = ", ".join(f"`{k} = {v}`" for k, v in s["overrides"].items())
    rows = [[r["variant"], _num(r["W_excursion_quarter"]), _num(r["W_excursion_half"]), _num(r["W_excursion_end"]),
             _num(r["W_excursion_max"]), f"{100 * r['saturated_fraction']:.0f} %",
             f"{_num(r['position_error_end'])} m", "no" if r["success"] else "yes: " + r["message"]]
            for r in comparison["rows"]]
    return [Heading(level, "Learning-law windup and its remedies"),
            Para(f"`{s['controller']}` on scenario `{s['scenario']}` with `torque_limit = {s['torque_limit']}` and "
                 f"{over}; projection bound W_max = {s['projection_bound']} (simulate options "
                 "`freeze_when_saturated`, `projection_bound`; toolbox.sim.antiwindup)."),
            Table(HEADER, rows, source="windup", caption="weight excursion |W - W(0)| without and with the remedies"),
            Bullets([f"the plain law winds up: {'yes' if comparison['plain_winds_up'] else 'no'}; the remedies keep "
                     f"the weights bounded: {'yes' if comparison['remedies_bounded'] else 'no'}",
                     comparison["note"]])]


def windup_section(comparison: dict, *, level: int = 2) -> list[str]:
    """:func:`windup_blocks` rendered as Markdown lines."""
    return render_markdown(windup_blocks(comparison, level=level)).splitlines()
