"""FMI 3.0 Model Exchange FMUs from CasADi expressions: :class:`OdeModel` -> :func:`build_fmu` -> bytes.

Contract
--------
An :class:`OdeModel` is an explicit ODE with named, documented variables::

    xdot = f(t, x, p, u),    y = g(t, x, p, u)

given as one CasADi ``Function`` ``rhs(t, x, p, u) -> (xdot, y)`` (SX or MX; the functions
it calls are generated into the FMU) plus a :class:`Variable` for every entry of ``x``
(continuous states, ``initial="exact"``: their start values are the initial state),
``p`` (tunable parameters with start values), ``u`` (continuous inputs) and ``y``
(outputs).  :func:`build_fmu` turns it into the bytes of a ``.fmu`` archive through
CasADi's ``DaeBuilder`` (``add``, ``eq(der(x), ...)``) -> ``export_fmu`` ->
``compile_fmu`` -> ``pack_fmu``: FMI 3.0, Model Exchange only (the importing tool
integrates; there is no co-simulation interface), a binary for this platform plus
the C sources.  Nothing here knows about robots (the models are assembled in
:mod:`toolbox.sim.fmu`).

Choices, each for a fact seen with CasADi 3.8.2 and FMPy 0.3.32:

* The FMI 3 headers (``fmi3Functions.h`` ...) are not in the CasADi wheel; FMPy ships
  them (the ``fmu`` extra of the project), or ``$NHBOT_FMI3_INCLUDE`` names a folder
  with them (:func:`fmi3_include_dir`; missing: a :class:`~toolbox.errors.UsageError`
  saying how to get them).
* Without an event indicator the generated ``fmi3GetEventIndicators`` returns
  ``fmi3Fatal``, so fixed-step importers (FMPy's ``Euler``) fail; every FMU gets one
  indicator that never crosses zero (``t + 1`` for ``t >= 0``), which costs the solver
  nothing and lets both CVode and fixed-step solvers run it.
* CasADi names its helper variables ``__assign__der(x)__``, which the ``structured``
  naming convention it declares does not allow (``fmpy.validation.validate_fmu``
  reports them); the model description is written with ``variableNamingConvention="flat"``
  instead, under which every name is legal.
* FMI 3 units need ``UnitDefinitions`` that ``DaeBuilder`` does not write (an undefined
  unit fails FMPy's validation); units are given in each variable's ``description``
  (``"... [m/s]"``).
* ``export_fmu`` writes into the current directory: the build runs in a temporary
  folder (the process's working directory is changed for the build, under a lock, and
  restored), and only the archive's bytes come out.  The model description carries
  CasADi's generation time stamp: two builds of one model differ in that attribute.
"""
from __future__ import annotations

import html
import os
import re
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

from toolbox.errors import UsageError

__all__ = ["Variable", "OdeModel", "build_fmu", "fmi3_include_dir", "FMI3_HEADERS", "INCLUDE_ENV"]

#: the headers ``compile_fmu`` needs
FMI3_HEADERS = ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h")
#: environment variable naming a folder with :data:`FMI3_HEADERS` (else FMPy's copy is used)
INCLUDE_ENV = "NHBOT_FMI3_INCLUDE"

_BUILD_LOCK = threading.Lock()  # export_fmu / compile_fmu / pack_fmu work in the current directory


@dataclass(frozen=True)
class Variable:
    """One model variable: ``name`` (unique in the model), ``start`` (states, parameters,
    inputs; ignored for outputs) and ``description`` (with the unit in brackets)."""

    name: str
    start: float = 0.0
    description: str = ""


@dataclass(frozen=True)
class OdeModel:
    """An explicit ODE ``xdot, y = rhs(t, x, p, u)`` with its variables (see the module docstring).

    ``name`` is the FMU's model identifier (a C identifier: letters, digits, ``_``);
    ``stop_time`` the default experiment's stop time (None: none)."""

    name: str
    rhs: ca.Function
    states: tuple[Variable, ...]
    parameters: tuple[Variable, ...] = ()
    inputs: tuple[Variable, ...] = ()
    outputs: tuple[Variable, ...] = ()
    stop_time: float | None = None

    def __post_init__(self) -> None:
        # an OdeModel is assembled by code, not typed by a user: a mismatch is a bug (ValueError)
        problems = []
        if not self.name.isidentifier() or not self.name.isascii():
            problems.append(f"name {self.name!r} is not a C identifier")
        f = self.rhs
        if f.n_in() != 4 or f.n_out() != 2:
            problems.append(f"rhs must be (t, x, p, u) -> (xdot, y), got {f}")
        else:
            sizes = {"t": (f.nnz_in(0), 1), "x": (f.nnz_in(1), len(self.states)),
                     "p": (f.nnz_in(2), len(self.parameters)), "u": (f.nnz_in(3), len(self.inputs)),
                     "xdot": (f.nnz_out(0), len(self.states)), "y": (f.nnz_out(1), len(self.outputs))}
            problems += [f"rhs.{k} has {a} entries, the model {b} variables" for k, (a, b) in sizes.items() if a != b]
        names = [v.name for v in (*self.states, *self.parameters, *self.inputs, *self.outputs)]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            problems.append(f"variable names used twice: {dup}")
        if problems:
            raise ValueError(f"OdeModel {self.name!r}: " + "; ".join(problems))


def fmi3_include_dir() -> Path:
    """The folder with the FMI 3 headers: ``$NHBOT_FMI3_INCLUDE``, else the copy FMPy ships
    (``fmpy/c-code``, found without importing FMPy).  Raises :class:`UsageError` saying how
    to get them when neither has them."""
    import importlib.util

    candidates = []
    env = os.environ.get(INCLUDE_ENV)
    if env:
        candidates.append(Path(env))
    else:
        spec = importlib.util.find_spec("fmpy")
        if spec is not None and spec.submodule_search_locations:
            candidates += [Path(p) / "c-code" for p in spec.submodule_search_locations]
    for folder in candidates:
        if all((folder / h).is_file() for h in FMI3_HEADERS):
            return folder
    where = f"${INCLUDE_ENV} = {env!r} has not" if env else "FMPy is not installed and nothing else provides"
    raise UsageError(f"FMU export needs the FMI 3.0 headers {', '.join(FMI3_HEADERS)} (the CasADi wheel does not "
                     f"ship them): {where} them; install the extra: pip install 'nhbot[fmu]' (FMPy ships the "
                     f"headers), or set {INCLUDE_ENV} to a folder with them")


def _dae(model: OdeModel) -> ca.DaeBuilder:
    dae = ca.DaeBuilder(model.name)
    t = dae.add("time", "independent", "continuous", {"description": "time [s]"})
    x = [dae.add(v.name, "local", "continuous", {"start": float(v.start), "initial": "exact",
                                                 "description": v.description}) for v in model.states]
    p = [dae.add(v.name, "parameter", "tunable", {"start": float(v.start), "description": v.description})
         for v in model.parameters]
    u = [dae.add(v.name, "input", "continuous", {"start": float(v.start), "description": v.description})
         for v in model.inputs]
    y = [dae.add(v.name, "output", "continuous", {"description": v.description}) for v in model.outputs]
    xdot, yv = model.rhs(t, ca.vertcat(*x), ca.vertcat(*p), ca.vertcat(*u))
    for i, xi in enumerate(x):
        dae.eq(dae.der(xi), xdot[i])
    for i, yi in enumerate(y):
        dae.eq(yi, yv[i])
    # one event indicator that never crosses zero (t + 1 > 0): see the module docstring
    dae.when(t < -1.0, [])
    if model.stop_time is not None:
        dae.set_stop_time(float(model.stop_time))
    return dae


def _exact_starts(text: str, model: OdeModel) -> str:
    """The model description with every start value written exactly (``repr``): ``export_fmu``
    prints them with 6 significant digits (``0.273923`` for ``0.27392337464290861``), while the
    binary holds the exact values; an importer that sets the description's starts would otherwise
    perturb them (by up to 5e-7 for a seeded weight)."""
    starts = {v.name: repr(float(v.start)) for v in (*model.states, *model.parameters, *model.inputs)}

    def exact(m: re.Match) -> str:
        value = starts.get(html.unescape(m.group(2)))
        return m.group(0) if value is None else f'{m.group(1)}{value}"'

    return re.sub(r'(name="([^"]*)" start=")[^"]*"', exact, text)


def build_fmu(model: OdeModel, *, include_dir: Path | None = None) -> bytes:
    """The ``.fmu`` archive of ``model`` (FMI 3.0 Model Exchange, binary for this platform and
    C sources) as bytes.  The headers come from :func:`fmi3_include_dir` unless given; a
    failing C compiler raises the CasADi error (a bug or a broken installation, not input)."""
    include = Path(include_dir) if include_dir is not None else fmi3_include_dir()
    dae = _dae(model)
    with _BUILD_LOCK, tempfile.TemporaryDirectory(prefix="nhbot-fmu-") as tmp:
        old = os.getcwd()
        os.chdir(tmp)
        try:
            files = dae.export_fmu({"no_warning": True, "with_serialization": False})
            md = Path("modelDescription.xml")
            text = md.read_text(encoding="utf-8")
            text = text.replace('variableNamingConvention="structured"', 'variableNamingConvention="flat"')
            md.write_text(_exact_starts(text, model), encoding="utf-8")
            files = dae.compile_fmu(files, {"include_dirs": [str(include)]})
            archive = dae.pack_fmu(files, {"path": f"{model.name}.fmu"})
            return Path(archive).read_bytes()
        finally:
            os.chdir(old)
