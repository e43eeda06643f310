"""Effects: small composable additions to the ideal pendulum.

An effect owns its parameters (rows like those of the parameter table) and
contributes terms to the linear model: mass, damping, stiffness, input or
sensor terms. The ideal pendulum is the model with no effects. Each effect's
:meth:`Effect.apply` receives the assembled :class:`~peterfmu.model.LinearModel`
and the parameter values, and returns the modified model.
"""
from __future__ import annotations

import contextlib
import importlib.util
import math
import sys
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
    fit: tuple[str, ...] | None = None
    """Parameters a fit of this effect frees (default: all of ``params``; may name table rows)."""
    search: dict = {}
    """Per fitted parameter, the range (lo, hi) of a coarse start grid, or absent: start at the
    default and refine locally (for parameters the likelihood is smooth in)."""
    degeneracy = ""
    """What this effect cannot be told apart from in one run (printed with the diagnosis)."""
    readout_only = False
    """True when the effect leaves the frequencies alone (its start grid is ranked by the likelihood
    directly, not by the line positions)."""

    def fit_names(self) -> tuple[str, ...]:
        return tuple(self.fit) if self.fit is not None else tuple(p.name for p in self.params)

    def adjust(self, values: dict) -> dict:
        """Parameter values the assembly uses (default: unchanged); for effects that act through
        the nominal parameters (e.g. moments of inertia)."""
        return values

    def apply(self, lin, values):
        """Return ``lin`` with this effect's terms added (default: unchanged)."""
        return lin


CATALOGUE: dict[str, type] = {}
"""Effects known by name."""


class EffectError(Exception):
    """A user's effect file or effect that fails (the message names it and what went wrong)."""


def register(cls):
    """Class decorator adding an effect to :data:`CATALOGUE`; its parameters must not be named like
    a table row (``--set`` and the fits would not know which is meant)."""
    from .parameters import MODELS, table
    rows = {p.name for m in MODELS for p in table(m)}
    clash = [p.name for p in cls.params if p.name in rows]
    if clash:
        raise ParameterError(f"effect {cls.name!r}: parameter {clash[0]!r} is a row of the parameter table: allowed "
                             "a name of its own (an effect frees a table row by listing it in Effect.fit)")
    CATALOGUE[cls.name] = cls
    return cls


def user_rows() -> tuple:
    """The parameters of every effect known, for ``--set`` where any effect may be fitted."""
    seen = {}
    for cls in CATALOGUE.values():
        for p in cls.params:
            seen.setdefault(p.name, p)
    return tuple(seen.values())


def apply(effect, lin, values):
    """``effect.apply(lin, values)``, checked: it must return a model. A user's effect (from an
    effect file) that raises is reported by name (:class:`EffectError`), not as the model being
    invalid there."""
    from .model import LinearModel
    user = type(effect).__module__.startswith("peterfmu_user_")
    try:
        out = effect.apply(lin, values)
    except ParameterError:
        raise
    except Exception as err:  # noqa: BLE001 (a user's code: any failure is reported by name)
        if not user:
            raise
        raise EffectError(f"effect {effect.name!r} ({type(effect).__module__[len('peterfmu_user_'):]}.py): apply "
                          f"raised {type(err).__name__}: {err}") from None
    if not isinstance(out, LinearModel):
        raise EffectError(f"effect {effect.name!r}: apply returned {type(out).__name__}: allowed the LinearModel it "
                          "was given, with the effect's terms added (return lin, or dataclasses.replace(lin, ...))")
    return out


@contextlib.contextmanager
def _as_peterfmu():
    """While a user's effect file is imported, ``peterfmu`` is this copy of the package (inside an
    FMU it runs under a name of its own; the file says ``from peterfmu.effects import Effect``)."""
    pkg = __name__.rpartition(".")[0]
    if pkg == "peterfmu":
        yield
        return
    saved = {}
    for name in [m for m in sys.modules if m == pkg or m.startswith(pkg + ".")]:
        alias = "peterfmu" + name[len(pkg):]
        saved[alias] = sys.modules.get(alias)
        sys.modules[alias] = sys.modules[name]
    try:
        yield
    finally:
        for alias, mod in saved.items():
            if mod is None:
                sys.modules.pop(alias, None)
            else:
                sys.modules[alias] = mod


def load_effect_file(path) -> list[type]:
    """Import a user's effect module and register the Effect subclasses it defines."""
    path = Path(path)
    if not path.is_file():
        raise ParameterError(f"effect file {str(path)!r} does not exist")
    spec = importlib.util.spec_from_file_location(f"peterfmu_user_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    try:
        with _as_peterfmu():
            spec.loader.exec_module(module)
    except SyntaxError as err:
        raise EffectError(f"effect file {str(path)!r}: syntax error at line {err.lineno}: {err.msg}") from None
    except Exception as err:  # noqa: BLE001 (a user's module: any failure is reported by name)
        raise EffectError(f"effect file {str(path)!r} fails on import: {type(err).__name__}: {err}") from None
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


def rotation(r):
    """exp(-[r]x) by Rodrigues' formula: I - (sin t / t) [r]x + ((1 - cos t) / t^2) [r]x^2, t = |r|;
    to first order I - [r]x. Exact, not linearized: a linearized frame rotation is not orthogonal,
    and at 0.05 rad its 1e-3 gain error is visible against lines 1e7 above the noise (it made a
    sensor rotation about z and a turned swing axis, physically the same, differ by 6e4 in
    log-likelihood)."""
    import numpy as np
    K = _skew(r)
    t2 = float(np.dot(r, r))
    if t2 < 1e-12:  # series of sin t / t and (1 - cos t) / t^2
        s, c = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        t = np.sqrt(t2)
        s, c = np.sin(t) / t, (1.0 - np.cos(t)) / t2
    return np.eye(3) - s * K + c * (K @ K)


@register
class SensorCrosstalk(Effect):
    """A readout frame rotated by the rotation vector (xtalk_rx, xtalk_ry, xtalk_rz) against the
    inertial frame (a tilted or rotated sensor housing): measured = exp(-[r]x) true (to first order
    (1 - [r]x) true), for the three translations and the three rotations alike.

    Same frequencies, no splitting: it only moves lines into other channels (z sees x by
    xtalk_ry, y sees x by xtalk_rz, ...). Indistinguishable in one run from a crossbar whose arms
    are turned by the same angle against the sensor (a_phi0 in the double model).
    """

    name = "sensor_crosstalk"
    explanation = ("readout mixing between channels from a tilted or rotated sensor housing: "
                   "same frequencies, lines appear in new channels, no splitting")
    params = tuple(Param(f"xtalk_r{a}", 0.0, "rad", -0.2, 0.2, f"rotation of the sensor frame about {a}",
                         "effect default: off") for a in "xyz")
    search = {f"xtalk_r{a}": (-0.05, 0.05) for a in "xyz"}
    readout_only = True
    degeneracy = ("with an isotropic pendulum only the vertical as the sensor reads it, exp(-[r]x) e_z, is "
                  "fixed: (rx, ry, rz) are one of a family turned about z")

    def apply(self, lin, values):
        import numpy as np
        from .model import with_terms
        mix = rotation([values[p.name] for p in self.params])
        block = np.kron(np.eye(2), mix)
        return with_terms(lin, Cq=block @ lin.Cq, Cv=block @ lin.Cv)


@register
class Misalignment(Effect):
    """TM principal axes tilted from the fibre by theta0 (about x) and eta0 (about y), seed paper
    eq. (1). The angles are table parameters; this effect only frees them in a fit.

    Under ``paper_eq1`` they split the swing into a doublet of dnu ~ 10.8 Hz/rad^2 (theta0^2 + eta0^2)
    with a Lissajous tilt -arctan(eta0/theta0) and put the swing into phi and z. In the consistent
    linearization the fibre tilts until the centre of mass is below P1, and the same angles barely
    split the swing (0.008 mHz at 36/-8.4 mrad): misalignment is then detectable only through the
    small channel content it adds, in very long, quiet records. phi0 acts only if I11 != I22 and is
    not fitted.
    """

    name = "misalignment"
    explanation = ("TM principal axes tilted from the fibre by theta0, eta0 (paper eq. 1); under eq. (1) a "
                   "tilted swing doublet with phi and z at the swing frequency, in the consistent model a "
                   "tilted equilibrium and almost no splitting")
    fit = ("theta0", "eta0")
    search = {"theta0": (-0.06, 0.06), "eta0": (-0.06, 0.06)}
    degeneracy = "(theta0, eta0) and (-theta0, -eta0) give the same doublet; only channel phases tell them apart"


def _swing_pair(lin):
    """Indices of the TM's swing coordinates (theta, eta) in ``lin``."""
    names = lin.coordinates
    th = next(i for i, c in enumerate(names) if c in ("theta", "theta_b"))
    et = next(i for i, c in enumerate(names) if c in ("eta", "eta_b"))
    return th, et


@register
class SwingAnisotropy(Effect):
    """Swing restoring stiffness larger by the fraction ``aniso_eps`` along the horizontal direction
    at ``aniso_alpha`` from x towards y (an anisotropic fibre clamp or support).

    Adds (eps K_theta_theta) (w . q)^2 / 2 to the potential with w = (sin alpha, -cos alpha) in
    (theta, eta): the horizontal displacement l_c (-eta, theta) projected on (cos alpha, sin alpha).
    The swing becomes a doublet split by ~eps/2 of the swing frequency whose upper line moves along
    alpha (the Lissajous tilt). No new channels.
    """

    name = "swing_anisotropy"
    explanation = ("swing stiffness differs along two horizontal axes (anisotropic clamp or support): a swing "
                   "doublet split by eps/2 of its frequency, Lissajous figure tilted by alpha, no new channels")
    params = (Param("aniso_eps", 0.0, "1", 0.0, 0.5, "fractional extra swing stiffness along aniso_alpha",
                    "effect default: off"),
              Param("aniso_alpha", 0.0, "rad", -math.pi / 2, math.pi / 2,
                    "direction of the stiffer swing axis, from x towards y", "effect default: 0"))
    search = {"aniso_eps": (0.0, 0.08), "aniso_alpha": (-math.pi / 2, math.pi / 2)}
    degeneracy = "eps and an eq. (1) misalignment give the same doublet; only the phi and z channels differ"

    def apply(self, lin, values):
        import numpy as np
        from .model import with_terms
        th, et = _swing_pair(lin)
        a = values["aniso_alpha"]
        w = np.zeros(len(lin.coordinates))
        w[th], w[et] = math.sin(a), -math.cos(a)
        K = lin.K + values["aniso_eps"] * lin.K[th, th] * np.outer(w, w)
        return with_terms(lin, K=K)


_FAMILIES = ("swing", "torsion", "bounce")


@register
class Damping(Effect):
    """Viscous modal damping per mode family: each undamped mode of the family gets the damping ratio
    loss/2, i.e. a quality factor Q = 1/loss (C = M V diag(loss omega) V^T M with V the mass-normalised
    modes).

    Viscous, not structural: a structural loss angle phi (K (1 + i phi)) has no causal time-domain
    form for an FMU; for one line it is the same as viscous damping with loss = phi at that line's
    frequency. A width shows only when it exceeds the record's resolution: loss > ~1 / (f T) for a
    line at f in a stretch of T seconds.
    """

    name = "damping"
    explanation = ("energy loss in the fibre or by gas: each line of a family (swing, torsion, bounce) gets a "
                   "width f/Q; viscous, Q = 1/loss; visible only when f/Q exceeds the record's resolution")
    params = tuple(Param(f"loss_{fam}", 0.0, "1", 0.0, 1.0, f"1/Q of the {fam} modes (viscous)",
                         "effect default: off (undamped)") for fam in _FAMILIES)
    degeneracy = "a width from damping and one from an unresolved doublet look alike in a short record"

    def apply(self, lin, values):
        import numpy as np
        from scipy.linalg import eigh
        from .model import with_terms
        w2, V = eigh(lin.K, lin.M)
        omega = np.sqrt(np.clip(w2, 0.0, None))
        base = [lin.coordinates[int(np.argmax(np.abs(V[:, k] * (lin.M @ V[:, k]))))].split("_")[0]
                for k in range(len(w2))]
        fam = {"theta": "swing", "eta": "swing", "phi": "torsion", "delta": "bounce"}
        loss = np.array([values[f"loss_{fam[b]}"] for b in base])
        MV = lin.M @ V
        return with_terms(lin, C=lin.C + MV @ np.diag(loss * omega) @ MV.T)


@register
class InertiaAsymmetry(Effect):
    """Different swing moments of inertia: I11 + I_asym / 2 and I22 - I_asym / 2 (the mean kept).

    Splits the swing into an x and a y line (no Lissajous tilt, unless phi0 turns the axes) by a
    relative ~I_asym / (2 (I + m l_cm^2)): for the paper's TM at most 3e-4 (|I_asym| <= I33 by the
    triangle inequality), 0.17 mHz, so it needs records of hours and strong swings.
    """

    name = "inertia_asymmetry"
    explanation = ("I11 != I22: the two swings differ slightly in frequency (x and y lines, untilted); "
                   "tiny for a TM whose swing inertia is mostly m l_cm^2")
    params = (Param("I_asym", 0.0, "kg.m2", -1.0, 1.0, "I11 - I22 (their mean kept)", "effect default: off"),)
    search = {"I_asym": (-3.6e-5, 3.6e-5)}
    degeneracy = "shifts the x and y swings apart, as a swing_anisotropy at alpha = 0 or 90 deg would"

    def adjust(self, values):
        out = dict(values)
        out["I11"] = values["I11"] + values["I_asym"] / 2
        out["I22"] = values["I22"] - values["I_asym"] / 2
        if min(out["I11"], out["I22"]) <= 0:
            raise ParameterError(f"parameter I_asym = {values['I_asym']!r} [kg.m2] makes a moment of inertia "
                                 f"non-positive: allowed |I_asym| < 2 min(I11, I22)")
        from .parameters import check_consistency
        check_consistency(out)
        return out


@register
class LeverCoupling(Effect):
    """The rotation readout sees the TM's horizontal displacement: phi_measured = phi + lever_kx x +
    lever_ky y (an optical lever or capacitive pick-up whose torsion reading moves with the cube, e.g.
    a beam hitting the mirror off its axis).

    Same frequencies, no splitting: the swing lines appear in phi, in proportion to the displacement
    along (lever_kx, lever_ky); a swing mode moving perpendicular to that direction stays out of phi.
    Under the paper's eq. (1) a misalignment makes the same pattern from the dynamics; only the
    doublet's other channels tell them apart.
    """

    name = "lever_coupling"
    explanation = ("the torsion readout picks up the TM's horizontal displacement (optical lever or pick-up "
                   "off axis): swing lines in phi, no new frequencies")
    params = (Param("lever_kx", 0.0, "rad/m", -1e3, 1e3, "phi readout per metre of x displacement",
                    "effect default: off"),
              Param("lever_ky", 0.0, "rad/m", -1e3, 1e3, "phi readout per metre of y displacement",
                    "effect default: off"))
    degeneracy = "under eq. (1), a misalignment puts the swing into phi in a similar pattern"
    search = {"lever_kx": (-30.0, 30.0), "lever_ky": (-30.0, 30.0)}
    readout_only = True

    def apply(self, lin, values):
        from .model import with_terms
        Cq, Cv = lin.Cq.copy(), lin.Cv.copy()
        Cq[5] += values["lever_kx"] * lin.Cq[0] + values["lever_ky"] * lin.Cq[1]
        Cv[5] += values["lever_kx"] * lin.Cv[0] + values["lever_ky"] * lin.Cv[1]
        return with_terms(lin, Cq=Cq, Cv=Cv)
