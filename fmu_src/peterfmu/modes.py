"""Eigenfrequencies and mode shapes: closed forms and the generalized eigenproblem."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.linalg import eigh

from .model import OUTPUTS, LinearModel

_FAMILY = {"theta": "swing", "eta": "swing", "phi": "torsion", "delta": "bounce"}
_DIRECTION = {"theta": "y", "eta": "x"}  # theta swings the TM along y, eta along x


@dataclass
class Mode:
    """One normal mode of the undamped linear model.

    Attributes
    ----------
    frequency_hz : float
        Eigenfrequency [Hz].
    name : str
        Family by the coordinate holding most of the mode's kinetic energy
        ("torsion", "swing x", "swing y", "bounce"; "... (crossbar)" or
        "... (TM)" in the double model).
    energy : dict
        Share of the kinetic energy per coordinate (sums to 1).
    channels : dict
        Relative amplitude per observable: |C v| / omega for the mass-normalised
        mode v (equal modal energy), divided by the largest over all modes in that
        channel, so 1 marks the mode that dominates the channel.
    shape : dict
        The mode shape per coordinate, mass-normalised (v^T M v = 1).
    tilt_deg : float or None
        Orientation of the TM's motion in the x-y plane, degrees from x towards y
        (the tilt of the Lissajous figure), for swing modes.
    """

    frequency_hz: float
    name: str
    energy: dict
    channels: dict
    shape: dict
    tilt_deg: float | None = None

    def as_dict(self):
        return asdict(self)


def closed_forms(v: dict) -> dict:
    """Uncoupled angular frequencies of the ideal 1-DoF pendulum [Hz].

    omega_t = sqrt(kappa_t / I33), omega_s = sqrt(m g l_cm / I'_ii) with
    I'_ii = I_ii + m l_cm^2, omega_b = sqrt(kappa_b / m) (seed paper, Sec. 2).
    """
    lcm = v["l0"] + v["l1"]
    f = lambda w2: math.sqrt(w2) / (2 * math.pi)  # noqa: E731
    return {
        "torsion": f(v["kappa_t"] / v["I33"]),
        "swing x": f(v["m"] * v["g"] * lcm / (v["I22"] + v["m"] * lcm ** 2)),
        "swing y": f(v["m"] * v["g"] * lcm / (v["I11"] + v["m"] * lcm ** 2)),
        "bounce": f(v["kappa_b"] / v["m"]),
    }


def _name(coord: str) -> str:
    base, _, body = coord.partition("_")
    name = _FAMILY[base]
    if base in _DIRECTION:
        name += " " + _DIRECTION[base]
    if body:
        name += " (crossbar)" if body == "a" else " (TM)"
    return name


def normal_modes(lin: LinearModel, l_c: float | None = None) -> list[Mode]:
    """Modes of ``lin`` (damping ignored), lowest frequency first.

    Solves K v = omega^2 M v (scipy.linalg.eigh, M symmetric positive definite).

    Parameters
    ----------
    l_c : float, optional
        Length [m] that turns the translations x, y, z into angles for the
        channel amplitudes (default: the model's own y/theta swing arm).
    """
    w2, V = eigh(lin.K, lin.M)
    omega = np.sqrt(np.clip(w2, 0.0, None))
    if l_c is None:
        l_c = abs(lin.Cq[1, lin.index(next(c for c in lin.coordinates if c.startswith("theta")))])
    resp = np.abs(lin.Cq @ V) / np.array([l_c] * 3 + [1.0] * 3)[:, None]
    scale = resp.max(axis=0, keepdims=True)
    rel = np.divide(resp, scale, out=np.zeros_like(resp), where=scale > 0)
    modes = []
    for k in range(len(w2)):
        v = V[:, k]
        ke = v * (lin.M @ v)
        ke = np.abs(ke) / np.abs(ke).sum()
        dominant = lin.coordinates[int(np.argmax(ke))]
        xy = lin.Cq[:2] @ v
        tilt = None
        if _FAMILY[dominant.split("_")[0]] == "swing" and np.hypot(*xy) > 0:
            tilt = math.degrees(math.atan(xy[1] / xy[0])) if xy[0] != 0 else 90.0
        modes.append(Mode(
            frequency_hz=float(omega[k] / (2 * math.pi)),
            name=_name(dominant),
            energy={c: float(e) for c, e in zip(lin.coordinates, ke)},
            channels={o: float(r) for o, r in zip(OUTPUTS, rel[:, k])},
            shape={c: float(x) for c, x in zip(lin.coordinates, v)},
            tilt_deg=tilt,
        ))
    return modes
