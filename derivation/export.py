"""Writing the derivation out: ``derived.json``, ``derivation.md``, ``errata.json``/``.md``.

Everything written here is deterministic (no timestamps, fixed orders, seeded
searches), so two runs give byte-identical files.  This module only renders the
files (``render_outputs``: {name: text}); ``python -m derivation`` writes them as one
set with the toolbox's single output writer (:class:`toolbox.core.outputs.OutputSet`).
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import sympy as sp

from . import symbols as S
from .control import CONDITIONS
from .derive import Derivation

PACKAGE_DIR = Path(__file__).resolve().parent

JSON_KEYS = (
    "M", "C", "B", "A", "S", "lambda", "Mbar", "Cbar", "Bbar", "Mbar_dot", "skew", "Y", "phi", "Y_base",
    "phi_base", "e_M", "error_dynamics", "vc", "vc_dot", "ec_dynamics", "c_kin", "gamma", "tau_bar",
    "tau_wheels", "learning_law", "L", "L_dot", "L_dot_terms", "robust_group", "L_dot_leftover",
    "L_dot_leftover_derived",
)


def source_hash() -> str:
    """sha256 over the derivation's own source files (what the output depends on)."""
    h = hashlib.sha256()
    for path in sorted(PACKAGE_DIR.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def latex(expr) -> str:
    names = S.latex_names()
    try:
        from .printed import LATEX_NAMES as printed_names

        names.update(printed_names)
    except ImportError:  # pragma: no cover - printed module always present in the package
        pass
    return sp.latex(expr, symbol_names=names, mat_delim="[")


def _shape(value) -> list:
    if isinstance(value, sp.MatrixBase):
        return [value.rows, value.cols]
    return [1, 1]


def quantities_json(derivation: Derivation) -> dict:
    out = {}
    for key in JSON_KEYS:
        value = derivation.quantities[key]
        out[key] = {"srepr": sp.srepr(value), "latex": latex(value), "shape": _shape(value)}
    return out


def model_json(d: Derivation) -> dict:
    return {"description": d.model.description, "symbols": d.symbols, "quantities": quantities_json(d)}


def derived_json(derivations: list[Derivation]) -> dict:
    return {
        "sympy_version": sp.__version__,
        "source_hash": source_hash(),
        "models": {d.model.name: model_json(d) for d in derivations},
    }


# --------------------------------------------------------------------------- Markdown
def _eq(lhs: str, value) -> str:
    return f"$$\n{lhs} = {latex(value)}\n$$\n"


def _model_section(d: Derivation, errata_rows: list[dict]) -> str:
    from .calculus import is_zero

    m, dyn, reg, trk, ctrl = d.model, d.dynamics, d.regressor, d.tracking, d.control
    lines = [f"## Model `{m.name}`\n", m.description + "\n"]
    for note in m.notes:
        lines.append(f"> {note}\n")
    lines.append("**Bodies** (robot frame: first axis forward, second to the left, origin at the pose point):\n")
    for b in m.bodies:
        spins = ", ".join(f"spin inertia ${latex(i)}$ about ${latex(a)}$" for i, a in b.spins)
        lines.append(
            f"- `{b.name}`: mass ${latex(b.mass)}$, yaw inertia about its mass centre ${latex(b.inertia)}$, "
            f"mass centre at $({latex(b.com[0])}, {latex(b.com[1])})$" + (f"; {spins}" if spins else "")
        )
    lines.append("\n**Constraints** $A(q)\\dot q = 0$: " + ", ".join(f"${latex(c)} = 0$" for c in m.constraints))
    lines.append("\n**Independent velocities**: " + ", ".join(f"${latex(s)} = {latex(e)}$" for s, e in m.velocities) + "\n")
    lines.append("### Dynamics from the constrained Lagrangian\n")
    lines.append("Kinetic energy:\n" + _eq("T", dyn.kinetic_energy))
    lines.append("Inertia matrix (Hessian of $T$ in $\\dot q$), Christoffel-symbol Coriolis matrix, input matrix (virtual power):\n")
    lines += [_eq("M(q)", dyn.M), _eq("C(q,\\dot q)", dyn.C), _eq("B(q)", dyn.B), _eq("A(q)", dyn.A)]
    lines.append(
        "$S(q)$ from $[A; V]^{-1}$ ($V$: the velocity definitions), "
        f"with $\\det [A; V] = {latex(dyn.frame_det)}$ (never zero, so $S$ has no singularity):\n"
    )
    lines.append(_eq("S(q)", dyn.S))
    lines.append(f"Checks: $A S = 0$ is {'verified' if is_zero(dyn.A * dyn.S) else 'FALSE'} (difference simplified to zero).\n")
    lines.append("Constraint force, convention $M\\ddot q + C\\dot q = B\\tau - A^T\\lambda$, on the constrained motion:\n")
    lines.append(_eq("\\lambda", dyn.lam))
    lines.append("Reduced dynamics $\\bar M\\dot\\nu + \\bar C\\nu + \\bar\\tau_d = \\bar B\\tau$, $\\nu = [v, \\omega]^T$:\n")
    lines += [_eq("\\bar M = S^T M S", dyn.Mbar), _eq("\\bar C = S^T(M\\dot S + C S)", dyn.Cbar), _eq("\\bar B = S^T B", dyn.Bbar)]
    skew_ok = is_zero(dyn.skew + dyn.skew.T)
    lines.append(_eq("\\dot{\\bar M} - 2\\bar C", dyn.skew))
    lines.append(f"Skew symmetry of $\\dot{{\\bar M}} - 2\\bar C$: {'verified' if skew_ok else 'FALSE'}.\n")
    lines.append("### Regressor and base parameters\n")
    lines.append("Extracted automatically from $\\bar M\\dot\\nu + \\bar C\\nu$ (linearity in $\\phi$ verified: $Y$ is free of parameters and $Y\\phi$ reproduces the dynamics):\n")
    lines += [_eq("Y(\\nu,\\dot\\nu)", reg.Y), _eq("\\phi", reg.phi)]
    lines.append("Base (identifiable) parameters:\n")
    lines += [_eq("Y_b", reg.Y_base), _eq("\\phi_b", reg.phi_base)]
    for note in reg.merged:
        lines.append(f"- {note}")
    lines.append("")
    lines.append("### Tracking\n")
    lines.append("Posture error (19), differentiated along $\\dot q = S\\nu$ and the reference unicycle (18), rewritten in error coordinates (general $d$):\n")
    lines += [_eq("e_M", trk.e_M), _eq("\\dot e_M", trk.error_dynamics)]
    lines.append("Kanayama et al.'s velocity law and its rate in closed form (chain rule through $\\dot e_M$: measured $\\nu$, reference $\\dot v_r, \\dot\\omega_r$; no measured acceleration):\n")
    lines += [_eq("v_c", trk.vc), _eq("\\dot v_c", trk.vc_dot)]
    lines.append("Velocity error $e_c = v_c - \\nu$; its dynamics with $\\bar\\tau = \\bar B\\tau$:\n")
    lines.append(_eq("\\bar M \\dot e_c", ctrl.ec_dynamics))
    lines.append("### Torque law, learning law and Lyapunov function\n")
    lines.append("Robust term shape $\\rho(e_c) = \\rho_{\\mathrm{sgn}}\\,\\mathrm{sgn}(e_c) + \\rho_{\\tanh}\\tanh(e_c/\\varepsilon)$ and the kinematic cross term $c_{kin} = \\partial \\dot L_{kin}/\\partial e_c$ (derived):\n")
    lines += [_eq("c_{kin}", ctrl.c_kin), _eq("\\gamma = -k_d\\rho(e_c) - \\kappa c_{kin}", ctrl.gamma)]
    lines.append(_eq("\\bar\\tau = Y(v_c,\\dot v_c)W + K_4 e_c - \\gamma", ctrl.tau_bar))
    lines.append("Lyapunov candidate (31):\n" + _eq("L", ctrl.L))
    lines.append(
        "Learning law: $\\dot L$ is formed along the closed loop with $\\dot W$ unknown ($\\dot{\\tilde\\phi} = -\\dot W$); "
        "requiring the coefficient of every $\\tilde\\phi_i$ to vanish gives (times the switch $\\sigma_W$, $+1$ as derived):\n"
    )
    lines.append(_eq("\\dot W", ctrl.learning_law))
    lines.append("**Proof of decrease.** With the derived switches ($\\sigma_W = 1$, $\\kappa = 1$), $\\dot L$ splits into manifestly non-positive terms, the robust group and a left-over:\n")
    lines.append("$$\n\\dot L = " + " ".join(f"{'+' if i else ''} \\left({latex(t)}\\right)" for i, t in enumerate(ctrl.L_dot_terms)) + " + e_c^T(\\bar\\tau_d - k_d\\rho(e_c)) + \\text{left-over}\n$$\n")
    lines.append("with the robust group\n" + _eq("e_c^T(\\bar\\tau_d - k_d\\rho(e_c))", ctrl.robust_group))
    lines.append("under the conditions: " + "; ".join(CONDITIONS) + ". With $\\rho = \\mathrm{sgn}$, $e_i(\\bar\\tau_{d,i} - k_{d,i}\\,\\mathrm{sgn}\\, e_i) \\le |e_i|(b_d - k_{d,i}) \\le 0$.\n")
    lines.append("Left-over (what the proof cannot absorb), by case:\n")
    lines.append("| case | left-over | proof holds |\n|---|---|---|")
    for label, expr in ctrl.leftover_cases.items():
        lines.append(f"| {label} | ${latex(expr)}$ | {'yes' if is_zero(expr) else 'no'} |")
    lines.append("")
    if errata_rows:
        lines.append(f"### Errata against the printed paper (model `{m.name}`)\n")
        lines.append(errata_table(errata_rows))
    return "\n".join(lines) + "\n"


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def errata_table(rows: list[dict]) -> str:
    out = ["| eq. | quantity | verdict | difference / condition | explanation |", "|---|---|---|---|---|"]
    for r in rows:
        diff = r.get("condition") or r.get("difference") or ""
        diff = f"${_cell(diff)}$" if diff and r["verdict"] != "matches" else ""
        out.append(f"| {r['equation']} | {_cell(r['quantity'])} | **{r['verdict']}** | {diff} | {_cell(r.get('explanation', ''))} |")
    return "\n".join(out) + "\n"


def errata_markdown(by_model: dict[str, list[dict]]) -> str:
    lines = [
        "# Errata: Hu & Yang, section 2, as printed vs as derived\n",
        "Each numbered equation of section 2 is transcribed as printed (`derivation/printed.py`) and compared "
        "with the derivation by computation (`derivation/errata.py`); no verdict is typed in. Verdicts: "
        "`matches`, `differs` (with the difference), `inconsistent` (cannot be evaluated as printed, e.g. "
        "dimensions), `holds-only-if` (with the condition).\n",
    ]
    names = [n for n, rows in by_model.items() if rows]  # the paper's models (a user model has no errata)
    others = [n for n, rows in by_model.items() if not rows]
    if others:
        lines.append("Not compared (not one of the paper's robot models; the printed equations are the paper's "
                     "robot's): " + ", ".join(f"`{n}`" for n in others) + ".\n")
    if len(names) > 1:
        lines.append("## Verdicts side by side\n")
        lines.append("| eq. | quantity | " + " | ".join(f"`{n}`" for n in names) + " |")
        lines.append("|---|---|" + "---|" * len(names))
        first = by_model[names[0]]
        for i, r in enumerate(first):
            cells = [by_model[n][i]["verdict"] if i < len(by_model[n]) else "" for n in names]
            lines.append(f"| {r['equation']} | {_cell(r['quantity'])} | " + " | ".join(cells) + " |")
        lines.append("")
    for name in names:
        rows = by_model[name]
        lines.append(f"## Model `{name}`\n")
        lines.append(errata_table(rows))
    return "\n".join(lines)


def model_markdown(d: Derivation, errata_rows: list[dict]) -> str:
    return _model_section(d, errata_rows)


def derivation_markdown(derivations: list[Derivation], errata_by_model: dict) -> str:
    sections = {d.model.name: model_markdown(d, errata_by_model.get(d.model.name, [])) for d in derivations}
    return assemble_markdown(sections)


def assemble_markdown(sections: dict[str, str]) -> str:
    head = [
        "# Derivation of Hu & Yang, section 2, from the constrained Lagrangian\n",
        "Generated by `python -m derivation` (SymPy "
        f"{sp.__version__}, source hash `{source_hash()}`). Nothing here is transcribed from the paper: every "
        "quantity is derived from the robot models in `derivation/models.py`; the paper's printed equations "
        "appear only in the errata tables ([errata.md](errata.md)).\n",
        "**Which robot is the paper's?** Working backwards from the printed $M(q)$ of (14) and the constraint (9): "
        "the cross terms $\\pm m d$ put the mass centre a distance $d$ *behind* the pose point $(x, y)$, and (9) puts the "
        "wheel axle there too. So the paper's equations describe a robot whose **mass centre lies on the wheel axle**, "
        "with $(x, y)$ a point a distance $d$ ahead of it and $I$ the yaw inertia **about $(x, y)$** ($I = I_C + m d^2$) — "
        "not about the mass centre, as the text says. The text's reading is model `com`.\n",
        "Models: " + ", ".join(f"[`{name}`](#model-{name})" for name in sections) + ".\n",
    ]
    return "\n".join(head) + "\n" + "\n".join(sections.values())


def model_outputs(d: Derivation, errata_rows: list[dict]) -> dict:
    """Everything written for one model, as plain data (cheap to pass between processes)."""
    return {"json": model_json(d), "markdown": model_markdown(d, errata_rows), "errata": errata_rows}


def render_outputs(outputs: dict[str, dict]) -> dict[str, str]:
    """Assemble the files from per-model outputs ({name: model_outputs(...)}, in order)."""
    errata_by_model = {name: out["errata"] for name, out in outputs.items()}
    errata_list = [{"model": name, **row} for name, rows in errata_by_model.items() for row in rows]
    derived = {
        "sympy_version": sp.__version__,
        "source_hash": source_hash(),
        "models": {name: out["json"] for name, out in outputs.items()},
    }
    return {
        "derived.json": json.dumps(derived, indent=1) + "\n",
        "errata.json": json.dumps(errata_list, indent=1) + "\n",
        "errata.md": errata_markdown(errata_by_model),
        "derivation.md": assemble_markdown({name: out["markdown"] for name, out in outputs.items()}),
    }


def render(derivations: list[Derivation], errata_by_model: dict) -> dict[str, str]:
    return render_outputs(
        {d.model.name: model_outputs(d, errata_by_model.get(d.model.name, [])) for d in derivations}
    )
