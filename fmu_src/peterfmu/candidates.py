"""What may be missing from a model: the catalogue's effects and the re-estimates of nominal
parameters, each a candidate of the diagnosis."""
from __future__ import annotations

from dataclasses import dataclass

from .effects import CATALOGUE
from .parameters import ParameterError, table

REESTIMATES = {
    "single": ("kappa_t", "kappa_b", "l0", "l1", "l_c", "I33", "m"),
    "double": ("kappa_t", "kappa_b", "l0", "l1", "l_c", "I33", "m", "a_kappa_t", "a_l0", "a_m"),
}
"""Nominal parameters offered as re-estimate candidates (each named by the parameter itself)."""
EXACTLY_DEGENERATE = (("kappa_t", "I33"), ("kappa_b", "m"))
"""Re-estimates one record cannot tell apart at all (the torsion line is sqrt(kappa_t / I33), the
bounce sqrt(kappa_b / m)), the usual suspect first: a fibre constant is known to a few per cent at
best (the seed paper's own kappa_b is off), a mass and a moment of inertia come from a balance and
a drawing. Where their fits tie, the diagnosis names the first (:func:`peterfmu.diagnose.prefer`)."""
REESTIMATE_DEGENERACY = {
    "kappa_t": "the torsion line fixes kappa_t / I33 only (an added torsional stiffness, e.g. electrostatic, "
               "is the same as a larger kappa_t in one run)",
    "I33": "the torsion line fixes kappa_t / I33 only",
    "kappa_b": "the bounce line fixes kappa_b / m only",
    "m": "the bounce line fixes kappa_b / m; the swing hardly depends on m",
    "l0": "the swing fixes mostly l0 + l1",
    "l1": "the swing fixes mostly l0 + l1",
    "l_c": "only the ratio of the translations to the swing angles shows l_c",
}
@dataclass
class Candidate:
    """Something that may be missing from a model: an effect, or a re-estimate of a parameter.

    Attributes
    ----------
    name : str
        Effect name or parameter name.
    effects : tuple of str
        Effects it adds to the model.
    fit : tuple of str
        Parameters it frees.
    explanation, degeneracy : str
        What it is physically; what it cannot be told apart from.
    """

    name: str
    effects: tuple
    fit: tuple
    explanation: str = ""
    degeneracy: str = ""


def candidates(model: str = "single") -> list[Candidate]:
    """The catalogue's effects (including user effects loaded so far) and the re-estimates."""
    out = []
    for name, cls in CATALOGUE.items():
        e = cls()
        out.append(Candidate(name, (name,), e.fit_names(), e.explanation, e.degeneracy))
    rows = {p.name: p for p in table(model)}
    for name in REESTIMATES[model]:
        out.append(Candidate(name, (), (name,), f"re-estimate of {name} ({rows[name].description})",
                             REESTIMATE_DEGENERACY.get(name, "")))
    return out


def candidate(name: str, model: str = "single") -> Candidate:
    """One candidate by name (an effect or a parameter)."""
    found = {c.name: c for c in candidates(model)}
    if name not in found:
        raise ParameterError(f"candidate {name!r} is unknown for the {model} model: allowed " + ", ".join(found))
    return found[name]
