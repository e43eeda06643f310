"""The FMI 2.0 co-simulation slave: a thin shell over :func:`peterfmu.model.assemble`.

No physics lives here. At initialization the slave reads its parameters,
validates them against the parameter table, assembles the linear model and
precomputes the exact zero-order-hold transition matrices; each ``do_step``
is then one matrix-vector product per state (see :mod:`peterfmu.statespace`).

The variables and their units, bounds and descriptions are generated from the
parameter table; :meth:`PendulumSlave.to_xml` adds what pythonfmu 0.7.0 leaves
out (units, min/max, UnitDefinitions and ModelStructure/InitialUnknowns).
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement

import numpy as np
from pythonfmu import Boolean, DefaultExperiment, Fmi2Causality, Fmi2Slave, Fmi2Variability, Real
from pythonfmu.enums import Fmi2Status

from . import __version__
from .effects import resolve
from .model import INPUT_UNITS, INPUTS, OUTPUT_UNITS, OUTPUTS, assemble, initial_state
from .parameters import ParameterError, Values, derived_note, table
from .statespace import Stepper

BUILD_CONFIG = "peterfmu_build.json"
"""File in the FMU's resources folder naming the effects built in (written by ``peterfmu build``)."""

UNIT_SYMBOLS = {
    "m": dict(m=1), "kg": dict(kg=1), "s": dict(s=1), "rad": dict(rad=1), "A": dict(A=1), "K": dict(K=1),
    "N": dict(kg=1, m=1, s=-2), "Hz": dict(s=-1), "V": dict(kg=1, m=2, s=-3, A=-1), "C": dict(s=1, A=1),
}
"""The symbols a unit of a parameter may be made of, in SI base-unit exponents (FMI 2.0 BaseUnit)."""


def base_unit(unit: str) -> dict:
    """The SI base-unit exponents of ``unit``, a product of symbols of :data:`UNIT_SYMBOLS` with
    integer powers joined by ``.``, over at most one ``/`` (``N.m/rad``, ``kg.m2``, ``m/s2``,
    ``rad/m``); a :class:`ParameterError` naming the unit where it is not one."""
    parts = unit.split("/")
    if len(parts) > 2 or not all(parts):
        raise ParameterError(f"unit {unit!r}: allowed products of {', '.join(UNIT_SYMBOLS)} with integer powers, "
                             "over at most one '/' (e.g. N.m/rad, kg.m2, m/s2)")
    out: dict = {}
    for sign, part in zip((1, -1), parts):
        for token in part.split("."):
            m = re.fullmatch(r"([A-Za-z]+)(-?\d+)?", token)
            if m is None or m.group(1) not in UNIT_SYMBOLS:
                raise ParameterError(f"unit {unit!r}: {token!r} is not one of {', '.join(UNIT_SYMBOLS)} with an "
                                     "integer power")
            power = sign * int(m.group(2) or 1)
            for base, e in UNIT_SYMBOLS[m.group(1)].items():
                out[base] = out.get(base, 0) + power * e
    return {k: e for k, e in out.items() if e}


_CLASSES: dict = {}


def slave_class(name: str, module: str, base: str, attrs: dict):
    """The slave class ``name`` of an FMU: a subclass of ``base`` (in this package's ``module``) with
    ``attrs``, made once per package copy (the FMU's entry point asks for it at each instantiation)."""
    import importlib
    key = (name, module, base, tuple(sorted(attrs.items())))
    if key not in _CLASSES:
        parent = getattr(importlib.import_module(f"{__package__}.{module}"), base)
        _CLASSES[key] = type(name, (parent,), {**attrs, "__module__": f"{__package__}.{module}"})
    return _CLASSES[key]


def _start_of(p, values):
    return values[p.name] if p.name in values else p.default


class RejectingSlave(Fmi2Slave):
    """A pythonfmu slave that rejects bad calls with fmi2Error instead of raising.

    pythonfmu turns a Python exception into fmi2Fatal; :meth:`_reject` logs the reason at error
    status and raises the Boolean ``peterfmu_error``, which the binary shim
    (``shim/fmi2_error_shim.c``) turns into fmi2Error.
    """

    def register_error_flag(self):
        self.peterfmu_error = False
        self.register_variable(Boolean(
            "peterfmu_error", causality=Fmi2Causality.local, variability=Fmi2Variability.discrete,
            description="true after a rejected call (bad parameter, input or step size); the log says why"))

    def _reject(self, message):
        """Log ``message`` at error status and raise the flag (returns False for do_step)."""
        self.log(f"{self.instance_name}: {message}", Fmi2Status.error)
        self.peterfmu_error = True
        return False

    def to_xml(self, model_options=dict()) -> Element:
        """pythonfmu's modelDescription plus ModelStructure/InitialUnknowns: the outputs are
        "calculated" (from start values), which pythonfmu does not list, so fmpy validate fails."""
        root = super().to_xml(model_options)
        structure = root.find("ModelStructure")
        outputs = structure.find("Outputs")
        if outputs is not None:
            initial = SubElement(structure, "InitialUnknowns")
            for unknown in outputs:
                SubElement(initial, "Unknown", index=unknown.get("index"))
        return root


class PendulumSlave(RejectingSlave):
    """Base of the SinglePendulum and DoublePendulum FMUs (set ``MODEL``)."""

    MODEL = "single"
    author = "peterfmu developers"
    license = "MIT"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.version = __version__
        self.description = (f"PETER torsion pendulum, {self.MODEL} model (peterfmu {__version__}): "
                            "linearized rigid-body dynamics, exact zero-order-hold stepping")
        self.default_experiment = DefaultExperiment(start_time=0.0, stop_time=1000.0, step_size=0.04)
        config = self._read_config()
        self._effects = resolve(config.get("effects", []), config.get("effect_files", []),
                                base=Path(self.resources) if self.resources else None)
        self._rows = table(self.MODEL) + [r for e in self._effects for r in e.params]
        start = dict(config.get("start", {}).get(self.MODEL, {}))  # (build --set)
        defaults = Values(self.MODEL, start, extra=tuple(r for e in self._effects for r in e.params)).values
        for p in self._rows:
            follows = p.derived and p.name not in start
            setattr(self, p.name, 0.0 if follows else _start_of(p, defaults))  # 0: follows (derived_note)
            var_cls = Boolean if p.kind == "bool" else Real
            self.register_variable(var_cls(
                p.name, causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed,
                description=p.description + (derived_note(p) if p.derived else ""),
                getter=self._getter(p), setter=self._setter(p.name)))
        self._u = np.zeros(len(INPUTS))
        self._u_bad = False
        self._y = [0.0] * len(OUTPUTS)
        for i, name in enumerate(INPUTS):
            self.register_variable(Real(name, causality=Fmi2Causality.input, variability=Fmi2Variability.continuous,
                                        description=f"{'force' if name[0] == 'F' else 'torque'} on the TM along "
                                                    f"{name[-1]} (inertial frame)",
                                        getter=lambda i=i: self._u[i], setter=self._input_setter(i)))
        for i, name in enumerate(OUTPUTS):
            what = "cube centre displacement" if i < 3 else "small rotation of the TM"
            self.register_variable(Real(name, causality=Fmi2Causality.output, variability=Fmi2Variability.continuous,
                                        description=f"{what} along/about {'xyz'[i % 3]}, from equilibrium",
                                        getter=lambda i=i: self._y[i]))
        self.register_error_flag()
        self._stepper = None
        by_name = {v.name: v.value_reference for v in self.vars.values()}
        self._output_vrs = [by_name[o] for o in OUTPUTS]

    # --- variables -------------------------------------------------------------------------------
    def _setter(self, name):
        def set_value(value):
            setattr(self, name, value)
        return set_value

    def _getter(self, p):
        """A parameter's value; a derived one (l_c) left at 0 reads as the value it follows."""
        if not p.derived:
            return lambda: getattr(self, p.name)

        def get_value():
            if getattr(self, p.name) != 0.0:
                return getattr(self, p.name)
            try:
                return float(self._assemble_values().values[p.name])
            except ParameterError:
                return 0.0
        return get_value

    def _input_setter(self, i):
        def set_value(value):
            self._u[i] = value
            if self._stepper is not None:
                self._stepper.set_input(i, value)
            self._check_inputs()
        return set_value

    def _check_inputs(self):
        """Note whether every input is finite: checked when an input is set, not at every step."""
        self._u_bad = not all(math.isfinite(v) for v in self._u)

    def _read_config(self) -> dict:
        if not self.resources:
            return {}
        path = Path(self.resources) / BUILD_CONFIG
        return json.loads(path.read_text()) if path.exists() else {}

    # --- FMI calls --------------------------------------------------------------------------------
    def _assemble(self):
        """The linear model of the parameters as they are now, and their values."""
        values = self._assemble_values()
        return assemble(self.MODEL, values, self._effects), values

    def _assemble_values(self):
        """The parameter values as set (a derived one at 0 follows what it is derived from)."""
        overrides = {p.name: getattr(self, p.name) for p in self._rows
                     if not p.derived or getattr(self, p.name) != 0.0}
        return Values(self.MODEL, overrides, extra=tuple(r for e in self._effects for r in e.params))

    def _stepper_of(self, x=None):
        """A Stepper for the parameters as they are now (from x, else the start state), or None
        after logging why not (fmi2Error through the shim)."""
        try:
            lin, values = self._assemble()
        except ParameterError as err:
            self._reject(str(err))
            return None
        except Exception as err:  # an unforeseen failure must still be an fmi2Error, not a fatal one
            self._reject(f"initialization failed: {err!r}")
            return None
        A, B, C, _ = lin.state_space()
        st = Stepper(A, B, initial_state(lin, values.values) if x is None else np.asarray(x, float), C)
        for i, u in enumerate(self._u):
            st.set_input(i, u)
        return st

    def exit_initialization_mode(self):
        self.peterfmu_error = False
        st = self._stepper_of()
        if st is not None:
            self._stepper = st
            self._y = st.y.tolist()

    def do_step(self, current_time, step_size):
        # the good path first and alone: this runs once per communication step
        st = self._stepper
        if st is not None and not self._u_bad and 0.0 <= step_size < math.inf:
            if self.peterfmu_error:
                self.peterfmu_error = False
            st.step(None, step_size)
            self._y = st.y.tolist()
            return True
        self.peterfmu_error = False
        if st is None:
            return self._reject("do_step called before a successful initialization")
        if not (step_size >= 0 and math.isfinite(step_size)):
            return self._reject(f"communication step size = {step_size!r} s: allowed a finite step >= 0")
        bad = [f"{n} = {u!r}" for n, u in zip(INPUTS, self._u) if not math.isfinite(u)]
        return self._reject(f"input {', '.join(bad)} at t = {current_time} s: allowed finite values")

    def get_real(self, vrs):
        """The six outputs in their own order come straight from the step's list (a co-simulation
        master asks for exactly these every step); anything else through pythonfmu's look-up.
        Before initialization the outputs are those of the start state of the parameters set so far
        (FMI 2.0: initial="calculated"), not zeros."""
        if vrs == self._output_vrs and self._stepper is not None:
            return self._y
        if self._stepper is None:
            self.peterfmu_error = False  # the shim reads the flag after a get in this mode
            if any(vr in self._output_vrs for vr in vrs):
                st = self._stepper_of()
                self._y = st.y.tolist() if st is not None else [0.0] * len(OUTPUTS)
        return super().get_real(vrs)

    # --- FMU state: the model's own state vector, not only the registered variables --------------
    def _get_fmu_state(self):
        state = super()._get_fmu_state()
        if self._stepper is not None:
            state["_x"] = self._stepper.x.tolist()
        state["_u"] = self._u.tolist()
        state["_y"] = list(self._y)
        return state

    def _set_fmu_state(self, state):
        """Restore variables, inputs and the dynamic state; the parameters restored are the ones
        stepped with (the matrices are rebuilt when they differ from the instance's own)."""
        state = dict(state)
        x, u, y = state.pop("_x", None), state.pop("_u", None), state.pop("_y", None)
        before = {p.name: getattr(self, p.name) for p in self._rows}
        super()._set_fmu_state(state)
        if u is not None:
            self._u[:] = u
        if self._stepper is not None and before != {p.name: getattr(self, p.name) for p in self._rows}:
            self.peterfmu_error = False
            st = self._stepper_of(x)
            if st is None:
                return
            self._stepper = st
        if x is not None and self._stepper is not None:
            self._stepper.x = np.array(x, dtype=float)
        if u is not None:
            self._u[:] = u
            if self._stepper is not None:
                for i, v in enumerate(self._u):
                    self._stepper.set_input(i, v)
            self._check_inputs()
        if y is not None:
            self._y = list(y)

    # --- modelDescription.xml ----------------------------------------------------------------------
    def to_xml(self, model_options=dict()) -> Element:
        root = super().to_xml(model_options)
        rows = {p.name: p for p in self._rows}
        units = {**{n: u for n, u in zip(INPUTS, INPUT_UNITS)}, **{n: u for n, u in zip(OUTPUTS, OUTPUT_UNITS)}}
        used = set()
        for sv in root.iter("ScalarVariable"):
            name = sv.get("name")
            real = sv.find("Real")
            if real is None:
                continue
            row = rows.get(name)
            unit = row.unit if row else units.get(name)
            if unit and unit != "1":
                real.set("unit", unit)
                used.add(unit)
            if row is not None:
                real.set("min", f"{row.lower:.16g}")
                real.set("max", f"{row.upper:.16g}")
                if row.derived and getattr(self, row.name) == 0.0:  # the getter reads the value in use;
                    real.set("start", "0.0")                          # the start is "follow" (derived_note)
        # UnitDefinitions come right after the CoSimulation element (FMI 2.0 schema order)
        unit_defs = Element("UnitDefinitions")
        for unit in sorted(used):
            u = SubElement(unit_defs, "Unit", name=unit)
            SubElement(u, "BaseUnit", {k: str(e) for k, e in base_unit(unit).items()})
        children = list(root)
        pos = [i for i, c in enumerate(children) if c.tag == "CoSimulation"][0] + 1
        root.insert(pos, unit_defs)
        return root
