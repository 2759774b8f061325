"""Figures of the study, drawn from results only (matplotlib, Agg; no pyplot state).

Every function takes result objects (:class:`~toolbox.sim.result.SimulationResult`)
or study records and returns a :class:`matplotlib.figure.Figure`;
:func:`save_figure` writes it as PNG and SVG.  Nothing here computes a metric
or runs a simulation.

``paper_figure(result)``            the four panels of the paper's Figs 3-5 (A path, B errors,
                                    C velocities, D wheel torques)
``error_overlay(items)``            position error of several runs on one log axis, events marked
``learning_figure(items, scenario)`` identifiable weight combinations against the true parameters
``lyapunov_figure(items)``          L(t) on a log axis
``metric_bars(panels, ...)``        a metric per run as bars, one panel per scenario (failed runs marked)
``tradeoff_figure(panels, ...)``    one metric against another (tracking error against chattering)
``compute_cost_figure(points, ...)`` tracking error against compute cost per control step, one point
                                    per controller, bounds apart (hollow grey squares, "(bound)")

Conventions (tests/test_report.py checks them on the Figure objects): every axis is labelled
with its quantity and its unit in brackets (a categorical axis names its categories); an
axis is logarithmic only when the values on it span more than a decade
(:func:`spans_decades`), linear otherwise; bounds (``Controller.kind == "bound"``) are drawn
as grey dashed lines labelled "(bound)", apart from the controllers.
"""
from __future__ import annotations

import hashlib
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from toolbox.codegen.verified import MANIFEST_SUFFIX, Store
from toolbox.core import jsonio
from toolbox.core.atomic import atomic_write_bytes
from toolbox.sim.result import SimulationResult, wrap_angle
from toolbox.model.controllers import CONTROLLERS
from toolbox.studies.study import MODEL_PARAMETERS, true_parameters

__all__ = [
    "error_overlay",
    "spans_decades",
    "learning_figure",
    "lyapunov_figure",
    "metric_bars",
    "paper_figure",
    "render_jobs",
    "save_figure",
    "png_metadata",
    "study_figure_jobs",
    "tradeoff_figure",
    "compute_cost_figure",
]

MAX_POINTS = 1000  # samples per drawn line (min/max envelope, so chattering stays visible)
STYLE = {
    "font.size": 8.0, "axes.titlesize": 9.0, "axes.labelsize": 8.0, "legend.fontsize": 7.0,
    "xtick.labelsize": 7.0, "ytick.labelsize": 7.0, "lines.linewidth": 1.1, "axes.grid": True,
    "grid.alpha": 0.3, "svg.fonttype": "none", "svg.hashsalt": "nhbot-study", "path.simplify": True,
}
COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
          "#bcbd22", "#17becf")


#: the ratio of the largest to the smallest magnitude above which an axis is logarithmic
DECADE = 10.0
BOUND_STYLE = {"color": "0.45", "ls": (0, (4, 2)), "lw": 1.0}


def spans_decades(values) -> bool:
    """True when the finite non-zero magnitudes of ``values`` span more than :data:`DECADE`."""
    a = np.abs(np.asarray(list(values) if not isinstance(values, np.ndarray) else values, dtype=float).ravel())
    a = a[np.isfinite(a) & (a > 0)]
    return a.size >= 2 and float(a.max()) / float(a.min()) > DECADE


def _figure(width: float, height: float) -> Figure:
    import matplotlib  # noqa: PLC0415

    matplotlib.rcParams.update(STYLE)
    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def _layout(fig: Figure, *, top: float = 0.9, bottom: float = 0.1, hspace: float = 0.45, wspace: float = 0.28,
            left: float = 0.08, right: float = 0.98) -> None:
    # a fixed layout: constrained/tight layout costs a text-extent pass per save
    fig.subplots_adjust(left=left, right=right, top=top, bottom=bottom, hspace=hspace, wspace=wspace)


def _envelope(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """At most ``max_points`` samples of ``y(t)``: per bin its minimum and maximum, in time order
    (so a chattering signal keeps its band instead of aliasing)."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    n = min(t.size, y.size)
    t, y = t[:n], y[:n]
    if n <= max_points:
        return t, y
    bins = max_points // 2
    width = -(-n // bins)  # ceil
    pad = bins * width - n
    yp = np.concatenate([y, np.full(pad, np.nan)]).reshape(bins, width)
    finite = np.isfinite(yp)
    any_finite = finite.any(axis=1)
    lo = np.where(finite, yp, np.inf).argmin(axis=1)
    hi = np.where(finite, yp, -np.inf).argmax(axis=1)
    first = np.minimum(lo, hi)
    second = np.maximum(lo, hi)
    base = np.arange(bins) * width
    idx = np.stack([base + first, base + second], axis=1).ravel()
    idx = np.minimum(idx, n - 1)
    yy = y[idx].copy()
    yy[np.repeat(~any_finite, 2)] = np.nan
    return t[idx], yy


def _plot(ax, t, y, *args, **kw):
    tt, yy = _envelope(t, y)
    return ax.plot(tt, yy, *args, **kw)


def _mark_events(ax, events, *, label: bool = False) -> None:
    for i, (te, text) in enumerate(events):
        ax.axvline(te, color="0.35", ls=":", lw=1.0, label=(text if label and i < 3 else None))


def _diverged_note(ax, result: SimulationResult) -> None:
    if result.diverged_at is not None or not result.success:
        msg = f"diverged at t = {result.diverged_at:.3g} s" if result.diverged_at is not None else "run failed"
        ax.text(0.5, 0.5, msg, transform=ax.transAxes, ha="center", va="center", color="#d62728",
                fontsize=9, bbox={"fc": "white", "ec": "#d62728", "alpha": 0.8})


def paper_figure(result: SimulationResult, *, title: str | None = None) -> Figure:
    """The four panels of the paper's Figs 3-5 for one run."""
    fig = _figure(8.0, 5.6)
    axs = fig.subplots(2, 2)
    t, q, ref = result.t, result.q, result.reference
    ev = result.events
    ax = axs[0, 0]
    stride = max(1, t.size // MAX_POINTS)
    ax.plot(ref[::stride, 0], ref[::stride, 1], "-", color="k", lw=1.2, label="reference path")
    ax.plot(q[::stride, 0], q[::stride, 1], "-.", color=COLORS[0], lw=1.2, label="robot path")
    ax.plot(q[0, 0], q[0, 1], "o", color=COLORS[0], ms=4, label="robot start")
    ax.plot(ref[0, 0], ref[0, 1], "s", color="k", ms=4, label="reference start")
    for te, _ in ev:
        k = int(np.searchsorted(t, te - 1e-12))
        if k < t.size and np.all(np.isfinite(q[k, :2])):
            ax.plot(q[k, 0], q[k, 1], "x", color="#d62728", ms=6, mew=1.5, label="event")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    ax.set_title("A: reference path and robot path")
    ax.legend(loc="best", framealpha=0.7)
    _diverged_note(ax, result)

    ax = axs[0, 1]
    _plot(ax, t, ref[:, 0] - q[:, 0], "-", color=COLORS[0], label="X error [m]")
    _plot(ax, t, ref[:, 1] - q[:, 1], "--", color=COLORS[1], label="Y error [m]")
    _plot(ax, t, wrap_angle(ref[:, 2] - q[:, 2]), "-.", color=COLORS[2], label="orientation error [rad]")
    _mark_events(ax, ev)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("error [m] (X, Y), [rad] (orientation)")
    ax.set_title("B: tracking errors")
    ax.legend(loc="upper right")

    ax = axs[1, 0]
    _plot(ax, t, result.nu[:, 0], "-", color=COLORS[0], label="v [m/s]")
    _plot(ax, t, result.nu[:, 1], "--", color=COLORS[1], label="omega [rad/s]")
    _plot(ax, t, ref[:, 3], ":", color="0.3", lw=0.9, label="v_r")
    _plot(ax, t, ref[:, 4], ":", color="0.6", lw=0.9, label="omega_r")
    _mark_events(ax, ev)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("velocity [m/s] (v), [rad/s] (omega)")
    ax.set_title("C: linear and angular velocities")
    ax.legend(loc="upper right")

    ax = axs[1, 1]
    if result.tau.size:
        ts = t[:-1]
        _plot(ax, ts, result.tau[:, 0], "-", color=COLORS[0], lw=0.9, label="tau_r [N m]")
        _plot(ax, ts, result.tau[:, 1], "--", color=COLORS[1], lw=0.9, label="tau_l [N m]")
    _mark_events(ax, ev)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("wheel torque [N m]")
    ax.set_title("D: wheel torques")
    ax.legend(loc="upper right")
    for ax in axs.ravel():
        ax.locator_params(nbins=5)  # fewer ticks: tick creation is most of the drawing time
    fig.suptitle(title or f"{result.scenario}: {result.controller}")
    _layout(fig, top=0.91, bottom=0.08, left=0.07)
    return fig


def error_overlay(panels: Mapping[str, Sequence[tuple[str, SimulationResult]]] | Sequence[tuple[str, SimulationResult]],
                  *, title: str = "", bounds: Sequence[str] = ()) -> Figure:
    """Position error of every run (label, result), one axis per panel (log when the errors
    span more than a decade), events marked.

    ``panels`` is a list of (label, result) for one axis, or a mapping
    panel title -> such a list for one axis each (side by side).  Runs whose label is in
    ``bounds`` are drawn in the bound style and labelled "(bound)"."""
    if not isinstance(panels, Mapping):
        panels = {"": list(panels)}
    n = max(len(panels), 1)
    fig = _figure(9.0 if n == 1 else min(4.2 * n, 12.6), 3.6)
    axs = np.atleast_1d(fig.subplots(1, n))
    styles = ("-", "--", "-.", ":")
    for ax, (name, items) in zip(axs, panels.items()):
        values = []
        ctrl_items = [(lab, res) for lab, res in items if lab not in bounds]
        bound_items = [(lab, res) for lab, res in items if lab in bounds]
        for i, (label, res) in enumerate(ctrl_items + bound_items):
            e = np.where(res.position_error > 0, res.position_error, np.nan)
            values.append(e)
            note = "" if (res.success and res.diverged_at is None) else " (diverged)"
            if label in bounds:
                _plot(ax, res.t, e, label=f"{label} (bound){note}", **BOUND_STYLE)
            else:
                _plot(ax, res.t, e, styles[(i // len(COLORS)) % 4], color=COLORS[i % len(COLORS)],
                      label=label + note)
        evs = items[0][1].events if items else ()
        for te, text in evs:
            ax.axvline(te, color="0.2", ls=":", lw=1.2)
            ax.annotate(text, (te, 1.0), xycoords=("data", "axes fraction"), xytext=(3, -10),
                        textcoords="offset points", fontsize=7, color="0.2", va="top")
        if values and spans_decades(np.concatenate(values)):
            ax.set_yscale("log")
        ax.locator_params(axis="x", nbins=6)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("position error [m]")
        ax.set_title(name)
        if n == 1:
            ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
        else:
            ax.legend(loc="lower left", fontsize=6.5)
    fig.suptitle(title)
    _layout(fig, top=0.86, bottom=0.14, wspace=0.3, right=0.78 if n == 1 else 0.98)
    return fig


def learning_figure(items: Sequence[tuple[str, SimulationResult]], scenario, *, model: str = "paper",
                    title: str = "") -> Figure:
    """Identifiable weight combinations (e.g. W1 and W2 - W3) against the true base
    parameters (m and I - m d^2, stepping at a payload change), plus the raw weights."""
    info = MODEL_PARAMETERS[model]
    B = np.array(info["base_matrix"])
    nb = B.shape[0]
    fig = _figure(8.0, 2.9 * math.ceil((nb + 1) / 2))
    axs = np.atleast_1d(fig.subplots(math.ceil((nb + 1) / 2), 2)).ravel()
    t_any = None
    for i, (label, res) in enumerate(items):
        if res.n_weights != B.shape[1]:
            continue
        est = res.W @ B.T
        for j in range(nb):
            _plot(axs[j], res.t, est[:, j], "-", color=COLORS[i % len(COLORS)],
                  label=f"{label}: {info['estimate_names'][j]}")
        for j in range(res.n_weights):
            _plot(axs[nb], res.t, res.W[:, j], ("-", "--", "-.", ":")[j % 4], color=COLORS[i % len(COLORS)],
                  lw=0.9, label=f"{label}: W{j + 1}")
        t_any = res.t if t_any is None else t_any
    if t_any is not None:
        p0 = scenario.params
        truth = np.array([B @ true_parameters(model, scenario.params_at(tk).m, scenario.params_at(tk).I, p0.d)
                          for tk in _change_points(t_any, scenario)])
        tp = _change_points(t_any, scenario)
        for j in range(nb):
            axs[j].step(tp, truth[:, j], where="post", color="k", lw=1.6, ls="--",
                        label=f"true {info['phi_base'][j]}")
    for j in range(nb):
        axs[j].set_title(f"{info['estimate_names'][j]} against {info['phi_base'][j]}")
        axs[j].set_xlabel("t [s]")
        axs[j].set_ylabel(f"{info['estimate_names'][j]}, {info['phi_base'][j]} [{PARAMETER_UNITS[info['phi_base'][j]]}]")
        axs[j].legend(loc="best", fontsize=6.5, framealpha=0.7)
        _mark_events(axs[j], scenario.events)
    axs[nb].set_title(f"raw weights W (phi = [{', '.join(info['phi'])}])")
    axs[nb].set_xlabel("t [s]")
    axs[nb].set_ylabel("W_i [" + ", ".join(dict.fromkeys(PARAMETER_UNITS[p] for p in info["phi"])) + "] (unit of phi_i)")
    axs[nb].legend(loc="center left", bbox_to_anchor=(1.02, 0.5), ncol=2, fontsize=6.5)
    _mark_events(axs[nb], scenario.events)
    for ax in axs[: nb + 1]:
        ax.locator_params(nbins=5)
    for ax in axs[nb + 1:]:
        ax.set_visible(False)
    fig.suptitle(title)
    _layout(fig, top=0.9, bottom=0.09)
    return fig


#: units of the physical parameters the weights estimate (MODEL_PARAMETERS' names)
PARAMETER_UNITS = {"m": "kg", "I": "kg m^2", "m d^2": "kg m^2", "d m": "kg m", "I - m d^2": "kg m^2",
                   "I + m d^2": "kg m^2"}


def _change_points(t: np.ndarray, scenario) -> np.ndarray:
    pts = [float(t[0])]
    if scenario.payload is not None and t[0] < scenario.payload.time <= t[-1]:
        pts.append(scenario.payload.time)
    pts.append(float(t[-1]))
    return np.array(pts)


def lyapunov_figure(items: Sequence[tuple[str, SimulationResult]], *, title: str = "") -> Figure:
    """``L(t)`` (``result.extras["L"]``) of each run (log axis when L spans more than a decade)."""
    fig = _figure(8.0, 3.2)
    ax = fig.subplots()
    events = ()
    values = []
    for i, (label, res) in enumerate(items):
        L = res.extras.get("L")
        if L is None:
            continue
        L = np.asarray(L, dtype=float)
        t = res.t[: L.size]
        _plot(ax, t, np.where(L > 0, L, np.nan), ("-", "--", "-.")[i % 3], color=COLORS[i % len(COLORS)],
              label=label)
        values.append(L)
        events = res.events
    _mark_events(ax, events, label=True)
    if values and spans_decades(np.concatenate(values)):
        ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("L [J]")
    ax.set_title(title)
    ax.legend(loc="upper right")
    _layout(fig, top=0.9, bottom=0.15)
    return fig


def metric_bars(panels: Mapping[str, Sequence[tuple[str, Mapping[str, float | None]]]], *, ylabel: str,
                title: str = "", log: bool | None = None, xlabel: str = "controller") -> Figure:
    """Grouped bars, one panel per key of ``panels`` (a scenario): for each
    ``(category, {series: value})`` a group of bars; ``None`` (a failed or diverged
    run) is drawn as a red 'failed' mark at the bottom of the axis.  ``log``: None
    (default) -- logarithmic only when the positive values span more than a decade."""
    n = max(len(panels), 1)
    fig = _figure(min(4.2 * n, 12.6), 3.8)
    axs = np.atleast_1d(fig.subplots(1, n))
    if log is None:
        allv = [v for groups in panels.values() for _, vals in groups for v in vals.values()
                if v is not None and math.isfinite(v)]
        log = bool(allv) and min(allv) > 0 and spans_decades(allv)
    for ax, (name, groups) in zip(axs, panels.items()):
        series = list(dict.fromkeys(s for _, vals in groups for s in vals))
        good = [v for _, vals in groups for v in vals.values()
                if v is not None and math.isfinite(v) and (v > 0 or not log)]
        floor = (min(good) / 3 if good else 1.0) if log else 0.0
        if good and not log:
            ax.set_ylim(min(0.0, min(good)) * 1.15 - 1e-9, max(0.0, max(good)) * 1.15 + 1e-9)
            if min(good) > 0 and not spans_decades(good):  # positive values within a decade: show the spread
                lo, hi = min(good), max(good)
                ax.set_ylim(max(0.0, lo - 0.6 * (hi - lo) - 0.02 * hi), hi + 0.25 * (hi - lo) + 0.02 * hi)
        width = 0.8 / max(len(series), 1)
        for j, ser in enumerate(series):
            xs, hs, fails = [], [], []
            for i, (_, vals) in enumerate(groups):
                if ser not in vals:
                    continue
                v = vals[ser]
                x = i - 0.4 + width * (j + 0.5)
                if v is None or not math.isfinite(v) or (log and v <= 0):
                    fails.append(x)
                else:
                    xs.append(x)
                    hs.append(v)
            bars = ax.bar(xs, hs, width=width * 0.95, color=COLORS[j % len(COLORS)], label=ser, alpha=0.9)
            if not log:
                signed = any(h < 0 for _, vals in groups for h in vals.values() if h is not None)
                ax.bar_label(bars, labels=[f"{h:+.3g}" if signed else f"{h:.4g}" for h in hs], fontsize=6,
                             padding=1)
            for x in fails:
                ax.text(x, 0.03, "failed", rotation=90, ha="center", va="bottom", color="#d62728", fontsize=6.5,
                        transform=ax.get_xaxis_transform())
                ax.plot([x], [0.015], "x", color="#d62728", ms=5, transform=ax.get_xaxis_transform())
        if log and good:
            ax.set_yscale("log")
            ax.set_ylim(bottom=floor)
        ax.set_xticks(np.arange(len(groups)), [c for c, _ in groups], rotation=35, ha="right", fontsize=7)
        ax.set_xlim(-0.6, len(groups) - 0.4)
        ax.set_title(name)
        ax.set_ylabel(ylabel)
        ax.set_xlabel(xlabel)
        if not log:
            ax.axhline(0.0, color="0.3", lw=0.8)
        if len(series) > 1 and ax is axs[0]:
            fig.legend(*ax.get_legend_handles_labels(), loc="lower center", ncol=min(len(series), 4), fontsize=7,
                       frameon=False)
    fig.suptitle(title)
    _layout(fig, top=0.86, bottom=0.3, wspace=0.32)
    return fig


def tradeoff_figure(panels: Mapping[str, Sequence[tuple[str, float | None, float | None]]], *, xlabel: str,
                    ylabel: str, title: str = "") -> Figure:
    """One panel per scenario: a point ``(x, y)`` per labelled run (an axis is logarithmic when
    its values span more than a decade); runs with a missing value are listed as failed."""
    n = max(len(panels), 1)
    fig = _figure(min(4.0 * n, 12.0), 3.4)
    axs = np.atleast_1d(fig.subplots(1, n))
    for ax, (name, rows) in zip(axs, panels.items()):
        failed = []
        for i, (label, xv, yv) in enumerate(rows):
            if xv is None or yv is None or not (xv > 0 and yv > 0):
                failed.append(label)
                continue
            ax.plot([xv], [yv], "o", color=COLORS[i % len(COLORS)], ms=6, label=label)
            ax.annotate(label, (xv, yv), xytext=(4, 4), textcoords="offset points", fontsize=6.5)
        if failed:
            ax.text(0.02, 0.02, "failed: " + ", ".join(failed), transform=ax.transAxes, fontsize=7,
                    color="#d62728")
        if len(ax.lines):
            xs = [ln.get_xdata()[0] for ln in ax.lines]
            ys = [ln.get_ydata()[0] for ln in ax.lines]
            if spans_decades(xs):
                ax.set_xscale("log")  # chattering spans decades; the tracking error does not
            if spans_decades(ys):
                ax.set_yscale("log")
            ax.margins(x=0.25, y=0.15)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(name)
    fig.suptitle(title)
    _layout(fig, top=0.85, bottom=0.15, wspace=0.3)
    return fig


def compute_cost_figure(points: Sequence[tuple[str, float | None, float | None, bool]], *, measured: str,
                        ylabel: str = "median IAE over the scenarios [m s]",
                        xlabel: str = "compute cost per control step [ns]", title: str = "") -> Figure:
    """Tracking error against compute cost: a point ``(x, y)`` per ``(label, x, y, is_bound)``.
    Controllers are filled circles, bounds hollow grey squares labelled "(bound)"; the x axis
    is logarithmic when the costs span more than a decade (the y axis likewise).  ``measured``
    (the machine and the date of the timing) is printed under the axis; points with a missing
    value are listed as not measured / not completed."""
    fig = _figure(6.4, 4.2)
    ax = fig.subplots(1, 1)
    missing, xs, ys, notes = [], [], [], []
    k = n_bounds = 0
    for label, xv, yv, bound in points:
        if xv is None or yv is None or not (math.isfinite(xv) and math.isfinite(yv) and xv > 0 and yv > 0):
            missing.append(label + (" (bound)" if bound else ""))
            continue
        xs.append(xv)
        ys.append(yv)
        if bound:
            ax.plot([xv], [yv], "s", mfc="none", mec=BOUND_STYLE["color"], ms=7, mew=1.3,
                    label="_nolegend_" if n_bounds else "bounds (use what no real controller has)")
            n_bounds += 1
            notes.append(ax.annotate(f"{label} (bound)", (xv, yv), xytext=(5, -9), textcoords="offset points",
                                     fontsize=6.5, color=BOUND_STYLE["color"]))
        else:
            ax.plot([xv], [yv], "o", color=COLORS[k % len(COLORS)], ms=6,
                    label="controllers" if k == 0 else "_nolegend_")
            notes.append(ax.annotate(label, (xv, yv), xytext=(5, 4), textcoords="offset points", fontsize=6.5))
            k += 1
    if xs:
        if spans_decades(xs):
            ax.set_xscale("log")
        if spans_decades(ys):
            ax.set_yscale("log")
        ax.margins(x=0.2, y=0.15)
        ax.legend(loc="best", fontsize=6.5, frameon=False)
        ax.autoscale_view()
        for note in notes:  # labels of points in the right quarter go to their left (inside the axes)
            fx = ax.transAxes.inverted().transform(ax.transData.transform(note.xy))[0]
            if fx > 0.75:
                note.set_ha("right")
                dx, dy = note.xyann
                note.xyann = (-dx, dy)
    if missing:
        ax.text(0.02, 0.02, "no point (not measured or no completed run): " + ", ".join(missing),
                transform=ax.transAxes, fontsize=6.5, color="#d62728")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    fig.suptitle(title or "Tracking error against compute cost per control step")
    import textwrap  # noqa: PLC0415

    fig.text(0.5, 0.01, "\n".join(textwrap.wrap(measured, 120)), ha="center", va="bottom", fontsize=6,
             color="0.3")
    _layout(fig, top=0.9, bottom=0.17, left=0.12, right=0.96)
    return fig


def save_figure(fig: Figure, directory: str | Path, stem: str, *, dpi: int = 100,
                formats: Sequence[str] = ("png", "svg")) -> dict[str, Path]:
    """Write ``fig`` as ``directory/stem.png`` and ``.svg``; returns format -> path."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    out = {}
    for fmt in formats:
        path = directory / f"{stem}.{fmt}"
        fig.savefig(path, dpi=dpi, format=fmt, metadata=_metadata(fmt, fig))
        out[fmt] = path
    return out


def _metadata(fmt: str, fig: Figure | None = None) -> dict:
    # no dates in the files: a regenerated report differs only where the numbers do
    if fmt == "svg":
        return {"Date": None}
    if fmt == "png":
        return png_metadata(fig) if fig is not None else {"Software": None}
    return {}


def figure_text(fig: Figure) -> list[str]:
    """Every visible string drawn in ``fig`` (titles, labels, tick labels, legends, annotations), in
    drawing order; tick labels exist only after a draw, so the figure is laid out first (no pixels)."""
    from matplotlib.text import Text  # noqa: PLC0415

    fig.draw_without_rendering()
    return [t.get_text() for t in fig.findobj(Text) if t.get_visible() and t.get_text()]


def png_metadata(fig: Figure) -> dict:
    """The PNG text chunks of a toolbox figure: no software/date stamp, and ``nhbot-text``, a digest of
    :func:`figure_text`.  :mod:`toolbox.core.equivalence` compares PNGs by pixels within a tolerance and
    their text chunks exactly, so a figure whose any label, title or tick changed is always rewritten."""
    import hashlib  # noqa: PLC0415

    digest = hashlib.sha256("\x1f".join(figure_text(fig)).encode("utf-8")).hexdigest()[:32]
    return {"Software": None, "nhbot-text": digest}


# --------------------------------------------------------------------------- the study's figures


@dataclass(frozen=True)
class FigureJob:
    """One figure to draw: ``fn(*args, **kwargs)`` saved as ``stem``; ``key`` names it in the report."""

    key: str
    stem: str
    fn: Callable[..., Figure]
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)
    cost: float = 1.0  # for ordering (largest first)

    def __post_init__(self) -> None:
        # a scenario given as a file (study --scenario path/to/my.toml) names a figure by its
        # file stem: no directory separators in a figure's file name
        if "/" in self.stem or "\\" in self.stem:
            import re

            last = re.split(r"[/\\]", self.stem)[-1].replace(".toml", "")
            object.__setattr__(self, "stem", re.sub(r"[^\w.-]+", "_", last).strip("_") or "scenario")
        from toolbox.core.names import file_stem  # noqa: PLC0415 - a scenario's name is data, not a path

        object.__setattr__(self, "stem", file_stem(self.stem))


def _metric(rec, key):
    v = rec.metrics.get(key) if rec.status == "ok" else None
    return v if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def study_figure_jobs(study) -> list[FigureJob]:
    """The figures of the report for a :class:`~toolbox.studies.study.Study`."""
    jobs: list[FigureJob] = []
    for sc in study.scenario_names:
        main = [r for _, r in study.table("main", sc)]
        with_result = [r for r in main if r.result is not None]
        for r in with_result:
            jobs.append(FigureJob(f"{sc}/{r.spec.controller}", f"{sc}-{r.spec.controller}", paper_figure,
                                  (r.result,), {"title": f"{sc}: {r.spec.controller}"}, cost=3.0))
        if with_result:
            bounds = [r.spec.controller for r in with_result if CONTROLLERS.get(r.spec.controller) is not None
                      and CONTROLLERS[r.spec.controller].is_bound]
            jobs.append(FigureJob(f"{sc}/overlay", f"{sc}-error-overlay", error_overlay,
                                  ([(r.spec.controller, r.result) for r in with_result],),
                                  {"title": f"{sc}: position error of every controller, bounds dashed grey",
                                   "bounds": bounds}, cost=2.0))
        learners = [r for r in main if r.learning is not None]
        if learners:
            jobs.append(FigureJob(f"{sc}/learning", f"{sc}-learning", learning_figure,
                                  ([(r.spec.controller, r.result) for r in learners], study.scenarios[sc]),
                                  {"model": "paper", "title": f"{sc}: learned weights against the true parameters"},
                                  cost=2.0))
        lys = [r for r in main if r.lyapunov is not None and r.spec.controller in ("nn", "nn-printed")]
        if lys:
            jobs.append(FigureJob(f"{sc}/lyapunov", f"{sc}-lyapunov", lyapunov_figure,
                                  ([(r.spec.controller, r.result) for r in lys],),
                                  {"title": f"{sc}: Lyapunov function L(t) of (31)"}, cost=1.0))
    scen = study.scenario_names
    # (a) time histories
    panels = {sc: [(lab, r.result) for lab, r in study.table("learning", sc) if r.result is not None] for sc in scen}
    panels = {k: v for k, v in panels.items() if v}
    if panels:
        jobs.append(FigureJob("ablation/learning", "ablation-learning", error_overlay, (panels,),
                              {"title": "(a) nn: baseline, without robust term, learning frozen"}, cost=2.0))
    # (b) IAE per learning law and Gamma
    panels = {}
    for sc in scen:
        groups: dict[str, dict[str, float | None]] = {}
        for _, r in study.table("gamma", sc):
            g = r.spec.overrides_dict().get("gains.Gamma")
            groups.setdefault(r.spec.controller, {})[f"Gamma = {g[0]:g} I" if g else "Gamma = 1 I"] = \
                _metric(r, "iae_position")
        if groups:
            panels[sc] = [(c, dict(sorted(v.items(), key=lambda kv: float(kv[0].split()[2]))))
                          for c, v in groups.items()]
    if panels:
        jobs.append(FigureJob("ablation/gamma", "ablation-gamma", metric_bars, (panels,),
                              {"ylabel": "IAE [m s]", "title": "(b) learning rate sweep", "xlabel": "learning law"}))
    # (c) tracking error against chattering
    panels = {sc: [(lab, _metric(r, "torque_variation_rate"), _metric(r, "iae_position"))
                   for lab, r in study.table("robust", sc)] for sc in scen}
    panels = {k: v for k, v in panels.items() if v}
    if panels:
        jobs.append(FigureJob("ablation/robust", "ablation-robust", tradeoff_figure, (panels,),
                              {"xlabel": "torque variation [N m/s]", "ylabel": "IAE [m s]",
                               "title": "(c) robust term: tracking error against chattering"}))
    # (d), (e): change of the IAE against each controller's baseline run
    for tname, title in (("step", "(d) integration step and zero-order hold: IAE change against dt = 1e-3"),
                         ("model", "(e) model readings: IAE change against the paper model at d = 0")):
        panels = {}
        for sc in scen:
            groups: dict[str, dict[str, float | None]] = {}
            base: dict[str, float | None] = {}
            for lab, r in study.table(tname, sc):
                if r.spec.variant == "baseline":
                    base[r.spec.controller] = _metric(r, "iae_position")
            for lab, r in study.table(tname, sc):
                if r.spec.variant == "baseline":
                    continue
                series = lab.split(", ", 1)[1] if ", " in lab else lab
                b, v = base.get(r.spec.controller), _metric(r, "iae_position")
                groups.setdefault(r.spec.controller, {})[series] = \
                    None if (b is None or v is None or b == 0) else 100.0 * (v / b - 1.0)
            if groups:
                panels[sc] = list(groups.items())
        if panels:
            jobs.append(FigureJob(f"ablation/{tname}", f"ablation-{tname}", metric_bars, (panels,),
                                  {"ylabel": "IAE change [%]", "title": title, "log": False}))
    return jobs


_PENDING: list[FigureJob] = []
_PENDING_DIR: Path | None = None


def _render(i: int) -> tuple[int, str | None]:
    job = _PENDING[i]
    try:
        fig = job.fn(*job.args, **job.kwargs)
        save_figure(fig, _PENDING_DIR, job.stem)
        return i, None
    except Exception as exc:  # noqa: BLE001 - one bad figure must not sink the report
        return i, f"{type(exc).__name__}: {exc}"


def default_cache_dir() -> Path:
    """``$NHBOT_FIGURE_CACHE`` if set, else ``<repo root>/.cache/figures``."""
    env = os.environ.get("NHBOT_FIGURE_CACHE")
    return Path(env) if env else Path(__file__).resolve().parents[2] / ".cache" / "figures"


def _digest(h, obj) -> None:
    """Feed a figure input into a hash: result arrays by content, scenarios by their data."""
    if isinstance(obj, SimulationResult):
        h.update(f"R:{obj.scenario}:{obj.controller}:{obj.success}:{obj.diverged_at}:{obj.events}".encode())
        for name in ("t", "q", "nu", "W", "tau", "reference", "vc"):
            a = np.ascontiguousarray(getattr(obj, name))
            h.update(f"{name}{a.shape}".encode())
            h.update(a.tobytes())
        for k in sorted(obj.extras):
            h.update(k.encode())
            h.update(np.ascontiguousarray(obj.extras[k]).tobytes())
    elif hasattr(obj, "to_dict") and hasattr(obj, "reference_spec"):  # a Scenario
        h.update(jsonio.dumps(obj.to_dict(), indent=None, sort_keys=True).encode())
    elif isinstance(obj, Mapping):
        h.update(b"{")
        for k in sorted(obj, key=str):
            h.update(repr(k).encode())
            _digest(h, obj[k])
        h.update(b"}")
    elif isinstance(obj, (list, tuple)):
        h.update(b"[")
        for x in obj:
            _digest(h, x)
        h.update(b"]")
    elif isinstance(obj, np.ndarray):
        h.update(np.ascontiguousarray(obj).tobytes())
    else:
        h.update(repr(obj).encode())


def job_key(job: FigureJob) -> str:
    """Content hash of a figure: its function, inputs, this module's source and matplotlib's version."""
    import matplotlib  # noqa: PLC0415

    h = hashlib.sha256()
    h.update(Path(__file__).read_bytes())
    h.update(matplotlib.__version__.encode())
    h.update(job.fn.__name__.encode())
    _digest(h, job.args)
    _digest(h, job.kwargs)
    return h.hexdigest()[:32]


def render_jobs(jobs: Sequence[FigureJob], directory: str | Path, *, workers: int = 2, progress: bool = False,
                cache: str | Path | None | bool = True, formats: Sequence[str] = ("png", "svg"),
                stats: dict | None = None) -> tuple[dict[str, str], list[str]]:
    """Draw and save ``jobs`` into ``directory`` (``workers`` forked processes when > 1).

    ``cache``: a directory of figures by content hash (:func:`job_key`; True: the
    default :func:`default_cache_dir`, False/None: no cache).  A figure whose inputs
    are unchanged is copied from there instead of drawn again; each cached figure is an
    entry of a :class:`toolbox.codegen.verified.Store` (``<key>.png``, ``<key>.svg`` and the
    manifest ``<key>.manifest.json`` with their SHA-256, written last), checked before it is
    copied: a corrupt or partial entry is drawn again.

    Returns ``key -> "figures/<stem>.png"`` (relative to the report) for the figures
    made, and the error messages of those that failed; ``stats`` (if given) receives
    ``drawn`` and ``cached`` counts."""
    global _PENDING, _PENDING_DIR
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    cache_dir = default_cache_dir() if cache is True else (Path(cache) if cache else None)
    store = Store(cache_dir).open() if cache_dir is not None else None
    done: dict[str, str] = {}
    errors: list[str] = []
    bar = None
    if progress:
        from toolbox.studies.study import ProgressBar  # noqa: PLC0415

        bar = ProgressBar(len(jobs))
    keys: dict[int, str] = {}
    todo = []
    for i, job in enumerate(jobs):
        if store is not None:
            keys[i] = job_key(job)
            cached = [store.read_bytes(keys[i], f".{fmt}") for fmt in formats]  # verified (manifest)
            if all(data is not None for data in cached):
                for data, fmt in zip(cached, formats):
                    atomic_write_bytes(directory / f"{job.stem}.{fmt}", data)
                manifest = store.manifest_path(keys[i])
                os.utime(manifest)  # recently used: kept by the pruning
                _collect(job, None, directory, done, errors, bar)
                continue
        todo.append(i)
    order = sorted(todo, key=lambda i: -jobs[i].cost)
    if stats is not None:
        stats.update(drawn=len(order), cached=len(jobs) - len(order))
    _PENDING, _PENDING_DIR = list(jobs), directory

    def finish(i, err):
        _collect(jobs[i], err, directory, done, errors, bar)
        if err is None and store is not None:
            for fmt in formats:
                tmp = store.temp_file(f".{fmt}")
                shutil.copyfile(directory / f"{jobs[i].stem}.{fmt}", tmp)
                store.publish(keys[i], f".{fmt}", tmp, inputs={"figure": jobs[i].stem}, keep_existing=False)

    try:
        ctx = None
        if workers > 1 and len(order) > 1:
            import multiprocessing as mp  # noqa: PLC0415

            if "fork" in mp.get_all_start_methods():
                ctx = mp.get_context("fork")
        if ctx is not None:
            _warm_up()  # fonts and caches loaded once, inherited by the forked workers
            with ctx.Pool(min(workers, len(order))) as pool:
                for i, err in pool.imap_unordered(_render, order, chunksize=1):
                    finish(i, err)
        else:
            for i in order:
                finish(*_render(i))
    finally:
        _PENDING, _PENDING_DIR = [], None
        if bar:
            bar.close()
    if cache_dir is not None and cache_dir.is_dir():
        _prune(cache_dir)
    return {j.key: done[j.key] for j in jobs if j.key in done}, errors


def _warm_up() -> None:
    fig = _figure(2.0, 1.5)
    ax = fig.subplots()
    ax.plot([0, 1], [1, 2], label="warm-up")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title("warm-up")
    import io  # noqa: PLC0415

    fig.savefig(io.BytesIO(), format="png", dpi=50)
    fig.savefig(io.BytesIO(), format="svg")


def _prune(cache_dir: Path, keep: int = 300) -> None:
    """Keep the ``keep`` most recently used figure entries (by their manifest's mtime);
    delete the others' files, manifest first (an entry without a manifest is a miss).  Only
    the cache's own names are touched (``<32 hex>[-<8 hex>].png|.svg|.manifest.json``): a
    user's file in the folder ``$NHBOT_FIGURE_CACHE`` names stays."""
    import re  # noqa: PLC0415

    own = re.compile(r"([0-9a-f]{32})(-[0-9a-f]{8})?\.(png|svg)\Z")
    manifests = sorted((m for m in cache_dir.glob(f"*{MANIFEST_SUFFIX}")
                        if re.fullmatch(r"[0-9a-f]{32}", m.name[: -len(MANIFEST_SUFFIX)])),
                       key=lambda p: p.stat().st_mtime, reverse=True)
    for m in manifests[keep:]:
        stem = m.name[: -len(MANIFEST_SUFFIX)]
        m.unlink(missing_ok=True)
        for p in cache_dir.glob(f"{stem}*"):
            if own.match(p.name) and p.is_file():
                p.unlink(missing_ok=True)
    live = {m.name[: -len(MANIFEST_SUFFIX)] for m in manifests[:keep]}
    for p in cache_dir.iterdir():  # figures of the unverified layout (no manifest): never used again
        hit = own.match(p.name)
        if hit and p.is_file() and not p.is_symlink() and hit.group(1) not in live:
            p.unlink(missing_ok=True)


def _collect(job, err, directory, done, errors, bar):
    if err is None:
        done[job.key] = f"{directory.name}/{job.stem}.png"
    else:
        errors.append(f"figure {job.stem}: {err}")
    if bar:
        bar.update(1, f"figure {job.stem}")
