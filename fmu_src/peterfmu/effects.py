"""Effects: small composable additions to the ideal pendulum.

An effect owns its parameters (rows like those of the parameter table) and
contributes terms to the linear model: mass, damping, stiffness, input or
sensor terms. The ideal pendulum is the model with no effects. Each effect's
:meth:`Effect.apply` receives the assembled :class:`~peterfmu.model.LinearModel`
and the parameter values, and returns the modified model.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

from .parameters import ParameterError, Param


class Effect:
    """Base class of an effect.

    Attributes
    ----------
    name : str
        Name used by ``--effect``.
    params : tuple of Param
        Parameters the effect owns (defaults must leave the model unchanged).
    explanation : str
        A short physical explanation, printed by the tool.
    """

    name = "effect"
    params: tuple[Param, ...] = ()
    explanation = ""

    def apply(self, lin, values):  # pragma: no cover - interface
        """Return ``lin`` with this effect's terms added."""
        raise NotImplementedError


CATALOGUE: dict[str, type] = {}
"""Effects known by name."""


def register(cls):
    """Class decorator adding an effect to :data:`CATALOGUE`."""
    CATALOGUE[cls.name] = cls
    return cls


def load_effect_file(path) -> list[type]:
    """Import a user's effect module and register the Effect subclasses it defines."""
    path = Path(path)
    if not path.is_file():
        raise ParameterError(f"effect file {str(path)!r} does not exist")
    spec = importlib.util.spec_from_file_location(f"peterfmu_user_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    found = [obj for obj in vars(module).values()
             if isinstance(obj, type) and issubclass(obj, Effect) and obj is not Effect]
    if not found:
        raise ParameterError(f"effect file {str(path)!r} defines no subclass of peterfmu.effects.Effect")
    for cls in found:
        register(cls)
    return found


def resolve(names, effect_files=(), base: Path | None = None) -> list[Effect]:
    """Effect instances for ``names`` (after loading ``effect_files``, relative to ``base``)."""
    for f in effect_files:
        load_effect_file(Path(base, f) if base else f)
    out = []
    for name in names:
        if name not in CATALOGUE:
            raise ParameterError(f"effect {name!r} is unknown: allowed " + (", ".join(CATALOGUE) or "(none yet)"))
        out.append(CATALOGUE[name]())
    return out


def _skew(r):
    import numpy as np
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


@register
class SensorCrosstalk(Effect):
    """A readout frame rotated by small angles (xtalk_rx, xtalk_ry, xtalk_rz) against the inertial
    frame (a tilted or rotated sensor housing): measured = (1 - [r]x) true, for the three
    translations and the three rotations alike.

    Same frequencies, no splitting: it only moves lines into other channels (z sees x by
    xtalk_ry, y sees x by xtalk_rz, ...). Indistinguishable in one run from a crossbar whose arms
    are turned by the same angle against the sensor (a_phi0 in the double model).
    """

    name = "sensor_crosstalk"
    explanation = ("readout mixing between channels from a tilted or rotated sensor housing: "
                   "same frequencies, lines appear in new channels, no splitting")
    params = tuple(Param(f"xtalk_r{a}", 0.0, "rad", -0.2, 0.2, f"rotation of the sensor frame about {a}",
                         "effect default: off") for a in "xyz")

    def apply(self, lin, values):
        import numpy as np
        from .model import with_terms
        mix = np.eye(3) - _skew([values[p.name] for p in self.params])
        block = np.kron(np.eye(2), mix)
        return with_terms(lin, Cq=block @ lin.Cq, Cv=block @ lin.Cv)
