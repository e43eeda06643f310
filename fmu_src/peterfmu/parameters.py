"""The one parameter table of peterfmu.

Everything else (the model, the FMU variables, the CLI ``--set`` option and the
parameter table in the README) is generated from :data:`PARAMETERS`.

Defaults of the TM and its fibre are the seed paper's footnote values. Two of
the footnote's units are wrong and are corrected here: kappa_b is a spring
constant [N/m = kg s^-2], not [kg m^2 s^-2], and kappa_t a torsion constant
[N m/rad]. ``g = 9.81 m/s^2``: the paper does not say which value it used, and
none of its numbers pins it down (its doublet coefficient 10.156 is not
reproduced by any plausible g, see the README).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

SMALL_ANGLE = 0.1
"""Largest |misalignment| [rad] accepted: the consistent linearization keeps the
misalignment exactly, but the paper's eq. (1) is first order in it and we test
both conventions up to this size."""


class ParameterError(ValueError):
    """A parameter value outside its documented range (names the parameter, its
    value and what is allowed)."""


@dataclass(frozen=True)
class Param:
    """One row of the parameter table.

    Attributes
    ----------
    name : str
        Name used by the model, the FMU variable, ``--set`` and the docs.
    default : float or bool
        Default value (``None`` for a derived default, see ``derived``).
    unit : str
        SI unit ("1" for dimensionless, "rad" for angles).
    lower, upper : float
        Allowed range.
    lower_open, upper_open : bool
        Whether the bound itself is excluded.
    description : str
        One line for the FMU modelDescription and the docs.
    source : str
        Where the default comes from.
    models : tuple of str
        Models that have this parameter ("single", "double").
    derived : str
        For a derived default: the expression it follows until set ("l0 + l1").
    """

    name: str
    default: float | bool | None
    unit: str
    lower: float
    upper: float
    description: str
    source: str = "seed paper, footnote 1"
    lower_open: bool = False
    upper_open: bool = False
    models: tuple = ("single", "double")
    derived: str = ""
    kind: str = "real"

    def allowed(self) -> str:
        """The allowed range as text, e.g. ``(0, 100] kg``."""
        if self.kind == "bool":
            return "true or false"
        lo = "(" if self.lower_open else "["
        hi = ")" if self.upper_open else "]"
        unit = "" if self.unit == "1" else f" {self.unit}"
        return f"{lo}{self.lower:g}, {self.upper:g}{hi}{unit}"

    def check(self, value) -> None:
        """Raise :class:`ParameterError` if ``value`` is not allowed."""
        if self.kind == "bool":
            if not isinstance(value, (bool, int)) or value not in (0, 1, True, False):
                raise ParameterError(f"parameter {self.name} = {value!r}: allowed {self.allowed()}")
            return
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ParameterError(
                f"parameter {self.name} = {value!r} is not a number: allowed {self.allowed()}") from None
        if not math.isfinite(v):
            raise ParameterError(f"parameter {self.name} = {v!r} is not finite: allowed {self.allowed()}")
        too_low = v <= self.lower if self.lower_open else v < self.lower
        too_high = v >= self.upper if self.upper_open else v > self.upper
        if too_low or too_high:
            raise ParameterError(f"parameter {self.name} = {v!r} [{self.unit}] is out of range: "
                                 f"allowed {self.allowed()}")


def _length(name, default, description, source="seed paper, footnote 1", **kw):
    return Param(name, default, "m", 0.0, 10.0, description, source, lower_open=True, **kw)


def _angle(name, description, bound=SMALL_ANGLE, **kw):
    return Param(name, 0.0, "rad", -bound, bound, description, "ideal pendulum: 0", **kw)


def _start(name, unit, description, bound, **kw):
    return Param(name, 0.0, unit, -bound, bound, description, "at rest", **kw)


_TM = [
    Param("m", 0.106, "kg", 0.0, 100.0, "TM mass (cube, shaft and mirror)", lower_open=True),
    Param("I11", 2.76e-4, "kg.m2", 0.0, 10.0, "TM principal moment of inertia about u1 (about its CM)",
          lower_open=True),
    Param("I22", 2.76e-4, "kg.m2", 0.0, 10.0, "TM principal moment of inertia about u2 (about its CM)",
          lower_open=True),
    Param("I33", 3.71e-5, "kg.m2", 0.0, 10.0, "TM principal moment of inertia about u3 (the fibre axis)",
          lower_open=True),
    _length("l0", 0.65, "TM fibre length at equilibrium (already stretched by the load), P1 to P2"),
    _length("l1", 0.11, "distance from the fibre's lower clamp P2 down to the TM centre of mass"),
    _length("l_c", None, "distance from P1 down to the TM cube centre (the sensed point)",
            source="paper gives no value: l0 + l1 (cube centre = centre of mass) unless set",
            derived="l0 + l1"),
    Param("kappa_t", 6.77e-9, "N.m/rad", 0.0, 1.0, "TM fibre torsion constant", lower_open=True),
    Param("kappa_b", 299.6, "N/m", 0.0, 1e7, "TM fibre axial (bouncing) spring constant EA/l0",
          "seed paper, footnote 1 (its unit kg m^2 s^-2 is a slip)", lower_open=True),
    Param("g", 9.81, "m/s2", 0.0, 100.0, "gravitational acceleration", "standard value; the paper gives none",
          lower_open=True),
    _angle("theta0", "misalignment of the TM principal axes from the fibre, about x (paper eq. 1)"),
    _angle("eta0", "misalignment of the TM principal axes from the fibre, about y (paper eq. 1)"),
    _angle("phi0", "misalignment of the TM principal axes about the fibre axis (matters if I11 != I22)",
           bound=math.pi),
    Param("paper_eq1", False, "1", 0, 1, "use the seed paper's eq. (1) instead of the consistent linearization",
          "project default: the consistent linearization", kind="bool"),
]

_STARTS = []
for _c, _u, _b, _what in (("theta", "rad", SMALL_ANGLE, "swing angle about x"),
                          ("eta", "rad", SMALL_ANGLE, "swing angle about y"),
                          ("phi", "rad", math.pi, "torsion angle"),
                          ("delta", "m", 0.01, "fibre elongation")):
    _STARTS.append(_start(f"{_c}_start", _u, f"initial TM {_what}, from equilibrium", _b))
    _STARTS.append(_start(f"{_c}_dot_start", f"{_u}/s", f"initial TM {_what} rate", 10 * _b))

_FIXED = "plausible value, fixed in the crossbar fit (README: crossbar parameters)"
_FITTED = "fitted to the paper's 2-DoF peaks: peterfmu fit-crossbar"
_CROSS = "flat cross: 0.55 a_I33 (fit)"
_D = ("double",)
_CROSSBAR = [
    Param("a_m", 3.969, "kg", 0.0, 100.0, "crossbar + counterweights mass", _FITTED, lower_open=True, models=_D),
    Param("a_I11", 0.05016, "kg.m2", 0.0, 10.0, "crossbar principal moment of inertia about u1 (about its CM)",
          _CROSS, lower_open=True, models=_D),
    Param("a_I22", 0.05016, "kg.m2", 0.0, 10.0, "crossbar principal moment of inertia about u2 (about its CM)",
          _CROSS, lower_open=True, models=_D),
    Param("a_I33", 0.09119, "kg.m2", 0.0, 10.0, "crossbar principal moment of inertia about u3 (yaw)",
          _FITTED, lower_open=True, models=_D),
    _length("a_l0", 1.226, "upper fibre length at equilibrium", _FITTED, models=_D),
    _length("a_l1", 0.3, "upper fibre's lower clamp Pa down to the crossbar centre of mass", _FIXED, models=_D),
    _length("a_arm", 0.3, "horizontal arm from the upper fibre axis to the TM fibre clamp P1 (along y)",
            _FIXED, models=_D),
    Param("a_drop", 0.0, "m", -1.0, 1.0, "height of Pa above the TM fibre clamp P1", _FIXED, models=_D),
    Param("a_kappa_t", 7.819e-6, "N.m/rad", 0.0, 1.0, "upper fibre torsion constant", _FITTED,
          lower_open=True, models=_D),
    Param("a_kappa_b", 7500.0, "N/m", 0.0, 1e7, "upper fibre axial spring constant EA/l", _FIXED,
          lower_open=True, models=_D),
    _angle("a_theta0", "misalignment of the crossbar principal axes from the upper fibre, about x", models=_D),
    _angle("a_eta0", "misalignment of the crossbar principal axes from the upper fibre, about y", models=_D),
    _angle("a_phi0", "misalignment of the crossbar principal axes about the upper fibre axis",
           bound=math.pi, models=_D),
]
for _c, _u, _b, _what in (("theta", "rad", SMALL_ANGLE, "swing angle about x"),
                          ("eta", "rad", SMALL_ANGLE, "swing angle about y"),
                          ("phi", "rad", math.pi, "torsion angle"),
                          ("delta", "m", 0.01, "upper fibre elongation")):
    _CROSSBAR.append(_start(f"a_{_c}_start", _u, f"initial crossbar {_what}, from equilibrium", _b, models=_D))
    _CROSSBAR.append(_start(f"a_{_c}_dot_start", f"{_u}/s", f"initial crossbar {_what} rate", 10 * _b,
                            models=_D))

PARAMETERS: dict[str, Param] = {p.name: p for p in _TM + _STARTS + _CROSSBAR}
"""The parameter table, by name."""

MODELS = ("single", "double")


def table(model: str = "single") -> list[Param]:
    """Rows of the parameter table that belong to ``model``."""
    if model not in MODELS:
        raise ParameterError(f"model {model!r} is unknown: allowed {', '.join(MODELS)}")
    return [p for p in PARAMETERS.values() if model in p.models]


@dataclass
class Values:
    """Resolved parameter values of one model: defaults, overridden by ``set``.

    Derived defaults (``l_c = l0 + l1``) follow their expression until set.
    """

    model: str = "single"
    overrides: dict = field(default_factory=dict)
    extra: tuple = ()
    """Rows contributed by effects (see :mod:`peterfmu.effects`)."""

    def __post_init__(self):
        if self.model not in _ROWS:
            _ROWS[self.model] = {p.name: p for p in table(self.model)}
        rows = dict(_ROWS[self.model])
        rows.update({p.name: p for p in self.extra})
        self.rows = rows
        for name, value in self.overrides.items():
            self._row(name).check(value)
        self.values = {}
        for name, p in rows.items():
            if name in self.overrides:
                v = self.overrides[name]
            elif p.derived:
                continue
            else:
                v = p.default
            self.values[name] = bool(v) if p.kind == "bool" else float(v)
        for name, p in rows.items():
            if name not in self.values:
                if p.derived not in _DERIVED:  # (compiled once: a search builds thousands of Values)
                    _DERIVED[p.derived] = compile(p.derived, f"<derived {name}>", "eval")
                self.values[name] = float(eval(_DERIVED[p.derived], {}, dict(self.values)))  # noqa: S307 (table text)
                p.check(self.values[name])
        check_consistency(self.values)

    def _row(self, name):
        if name not in self.rows:
            raise ParameterError(f"parameter {name!r} is unknown for the {self.model} model: allowed "
                                 + ", ".join(self.rows))
        return self.rows[name]

    def __getitem__(self, name):
        return self.values[name]


_ROWS = {}
"""The table's rows of each model by name (:class:`Values`)."""
_DERIVED = {}
"""The derived defaults' expressions, compiled."""


def check_consistency(v: dict) -> None:
    """Checks that involve several parameters (raise :class:`ParameterError`).

    The principal moments of a rigid body obey the triangle inequalities
    I_i <= I_j + I_k; the sensed cube centre must lie below the fibre's clamp.
    """
    for prefix in ("", "a_"):
        if prefix + "I11" not in v:
            continue
        moments = {n: v[prefix + n] for n in ("I11", "I22", "I33")}
        for n, val in moments.items():
            others = sum(x for k, x in moments.items() if k != n)
            if val > others * (1 + 1e-12):
                raise ParameterError(
                    f"parameter {prefix}{n} = {val!r} [kg.m2] exceeds the sum of the other two principal "
                    f"moments ({others!r}): allowed {prefix}{n} <= " + " + ".join(
                        prefix + k for k in moments if k != n) + " (a rigid body's triangle inequality)")
    if "l_c" in v and v["l_c"] <= v["l0"]:
        raise ParameterError(f"parameter l_c = {v['l_c']!r} [m] is above the fibre's lower clamp: "
                             f"allowed l_c > l0 = {v['l0']!r} m")


def derived_note(p) -> str:
    """What an FMU's description says of a parameter that follows others by default (l_c): its
    start value 0 means "follow", so a host that writes every start value does not freeze it."""
    return f" (0, its start value: follows {p.derived}; a positive value sets it; read: the value in use)"


def parse_assignment(text: str, model: str = "single", extra=()) -> tuple[str, float | bool]:
    """Parse ``NAME=VALUE`` (from ``--set``) against the table.

    ``extra`` are rows of effects (see :mod:`peterfmu.effects`) that may be set too.

    Raises
    ------
    ParameterError
        Unknown name, malformed text or a value outside the allowed range.
    """
    if "=" not in text:
        raise ParameterError(f"--set {text!r} is not NAME=VALUE (e.g. --set theta0=0.036)")
    name, raw = (s.strip() for s in text.split("=", 1))
    rows = {p.name: p for p in table(model)}
    rows.update({p.name: p for p in extra})
    if name not in rows:
        raise ParameterError(f"--set {text!r}: parameter {name!r} is unknown for the {model} model: allowed "
                             + ", ".join(rows))
    p = rows[name]
    if p.kind == "bool":
        low = raw.lower()
        if low not in ("true", "false", "1", "0"):
            raise ParameterError(f"parameter {name} = {raw!r}: allowed true or false")
        value = low in ("true", "1")
    else:
        try:
            value = float(raw)
        except ValueError:
            raise ParameterError(f"parameter {name} = {raw!r} is not a number: allowed {p.allowed()}") from None
    p.check(value)
    return name, value
