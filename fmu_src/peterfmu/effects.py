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
