"""Synthetic measurements: the linear model driven by white force/torque noise, seen through white
sensor noise, sampled exactly (the data the tests and the demo replay).

Between samples the excitation is continuous white noise of one-sided level ``force_asd`` [N/sqrt(Hz)
on each translation, N m/sqrt(Hz) on each rotation of the TM]; its exact discrete-time effect over a
sample period T is a Gaussian state increment with covariance

    Qd = int_0^T e^{A s} B W B^T e^{A^T s} ds,   W = diag(asd^2 / 2)  (two-sided PSD),

obtained from one matrix exponential (Van Loan 1978). Sensor noise: white, ``sensor_asd`` per
channel [m/sqrt(Hz) or rad/sqrt(Hz)], i.e. a standard deviation asd sqrt(fs / 2) per sample; and
optionally the readout noise states of the exact likelihood's model (:class:`peterfmu.kalman.Noise`),
sampled as that model has them: a random-walk drift per channel (increments of variance
a^2 T / 2, a the one-sided ASD of its rate), and Ornstein-Uhlenbeck noise at corners f_c (per
sample x' = e^{-w_c T} x + a step of variance s (1 - e^{-2 w_c T}), stationary variance
s = a^2 w_c / 4 for PSD a^2 / (1 + (f / f_c)^2), the start drawn from it).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import cholesky, expm

from .model import OUTPUTS, assemble, initial_state
from .parameters import ParameterError, Values
from .statespace import zoh

DEFAULT_FORCE_ASD = (3e-10, 3e-10, 3e-9, 1e-13, 1e-13, 1e-13)
"""White force [N/sqrt(Hz)] on F_x F_y F_z and torque [N m/sqrt(Hz)] on tau_x tau_y tau_z: enough that
every line of the paper's pendulum (torsion, both swings, bounce) stands well above the default
sensor noise in a 2 h record, so a hidden effect at the sizes of the README's "Where detectability
ends" shows (at 1e-12 / 1e-15 the swing and the bounce stay below the sensor noise, and a swing
effect hidden in a default record cannot be seen at all). What sets
the torsion frequency (kappa_t, I33) is pinned only weakly in 2 h records, whatever the
excitation: see the README, "Fit with uncertainties, synthetic records"."""
DEFAULT_SENSOR_ASD = (1e-9, 1e-9, 1e-9, 1e-8, 1e-8, 1e-8)
"""White sensor noise on x y z [m/sqrt(Hz)] and theta eta phi [rad/sqrt(Hz)]."""


MAX_SAMPLES = 20_000_000
"""Most samples of one synthetic record (about 9 days at 25 Hz; ~3 GB while it is made)."""


def check_arguments(duration, fs, seed, force_asd, sensor_asd) -> int:
    """The number of samples, or a :class:`ParameterError` naming the argument, its value and what is
    allowed (a record is never clipped or made of NaN)."""
    for name, value, unit in (("duration", duration, "s"), ("fs", fs, "Hz")):
        if not (isinstance(value, (int, float, np.integer, np.floating)) and np.isfinite(value) and value > 0):
            raise ParameterError(f"{name} {value!r} {unit}: allowed a finite positive number")
    n = int(round(duration * fs))
    if not 2 <= n <= MAX_SAMPLES:
        raise ParameterError(f"duration {duration:g} s at fs {fs:g} Hz is {duration * fs:.4g} samples: allowed 2 to "
                             f"{MAX_SAMPLES:.3g} (about {MAX_SAMPLES / 25 / 86400:.0f} days at 25 Hz)")
    if not (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and 0 <= seed < 2 ** 63):
        raise ParameterError(f"seed {seed!r}: allowed an integer from 0 to 2^63 - 1")
    for name, asd, names in (("force_asd", force_asd, ("F_x", "F_y", "F_z", "tau_x", "tau_y", "tau_z")),
                             ("sensor_asd", sensor_asd, OUTPUTS)):
        a = np.asarray(asd, float)
        if a.shape != (6,):
            raise ParameterError(f"{name} {tuple(asd)!r}: allowed 6 values ({', '.join(names)})")
        for k, v in zip(names, a):
            if not (np.isfinite(v) and v >= 0):
                raise ParameterError(f"{name} of {k} {float(v)!r}: allowed a finite ASD >= 0")
    return n


@dataclass
class Synthetic:
    """A synthetic record: time [s], outputs (N, 6) in :data:`OUTPUTS` order, and how it was made."""

    time: np.ndarray
    outputs: np.ndarray
    seed: int
    overrides: dict

    def to_csv(self, path, channels=OUTPUTS):
        """Write the contract's CSV (``time`` + ``channels``)."""
        idx = [OUTPUTS.index(c) for c in channels]
        np.savetxt(path, np.column_stack([self.time, self.outputs[:, idx]]), delimiter=",",
                   header=",".join(["time", *channels]), comments="", fmt="%.17g")

    def to_hdf5(self, path, channels=OUTPUTS, dtype="float64"):
        """Write the HDF5 layout :func:`peterfmu.measurement.read_hdf5` reads: one dataset per channel
        plus ``time``, compressed; ``dtype="float32"`` halves the file (7 significant digits)."""
        import h5py
        with h5py.File(path, "w") as f:
            f.create_dataset("time", data=self.time)
            for c in channels:
                f.create_dataset(c, data=self.outputs[:, OUTPUTS.index(c)].astype(dtype), compression="gzip",
                                 shuffle=True)


def process_noise(A, G, W, T):
    """Covariance of the state increment over T [s] for white noise of two-sided PSD W entering by G."""
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A * T
    M[:n, n:] = G @ W @ G.T * T
    M[n:, n:] = A.T * T
    E = expm(M)
    phi = E[n:, n:].T
    Q = phi @ E[:n, n:]
    return 0.5 * (Q + Q.T)


def check_readout(drift_asd, red_hz, red_asd):
    """The readout-noise arguments of :func:`synthesize` as arrays (drift (6,), corners (k,), levels
    (k, 6)), or a :class:`ParameterError` naming the one out of range."""
    def array(value, shape=None):
        try:
            a = np.asarray(value, float)
            return a.reshape(shape) if shape is not None else a
        except (TypeError, ValueError):
            return None

    drift = np.zeros(6) if drift_asd is None else array(drift_asd)
    if drift is None or drift.shape != (6,) or not np.all(np.isfinite(drift) & (drift >= 0)):
        raise ParameterError(f"drift_asd {drift_asd!r}: allowed 6 finite ASDs >= 0 ({', '.join(OUTPUTS)})")
    corners = array(red_hz, -1)
    if corners is None or not np.all(np.isfinite(corners) & (corners > 0)):
        raise ParameterError(f"red_hz {red_hz!r}: allowed corner frequencies > 0 Hz")
    levels = array(red_asd, (len(corners), -1)) if len(corners) else np.zeros((0, 6))
    if levels is None or levels.shape != (len(corners), 6) or not np.all(np.isfinite(levels) & (levels >= 0)):
        raise ParameterError(f"red_asd {red_asd!r}: allowed, per corner of red_hz, 6 finite ASDs >= 0")
    return drift, corners, levels


def readout_noise(n, fs, seed, drift, corners, levels) -> np.ndarray:
    """(n, 6) samples of the drifts and the Ornstein-Uhlenbeck readout noise (module docstring), from
    their own stream of ``seed`` (the white noise of a record is the same with or without them)."""
    out = np.zeros((n, 6))
    rng = np.random.default_rng([seed, 1])
    T = 1.0 / fs
    for j in range(6):
        if drift[j] > 0:
            out[:, j] += np.cumsum(rng.standard_normal(n)) * (drift[j] * np.sqrt(T / 2.0))
    from scipy.signal import lfilter
    for fc, row in zip(corners, levels):
        wc = 2.0 * np.pi * fc
        a = np.exp(-wc * T)
        for j in range(6):
            if row[j] > 0:
                stat = row[j] ** 2 * wc / 4.0
                e = rng.standard_normal(n) * np.sqrt(stat * (1.0 - a * a))
                e[0] = rng.standard_normal() * np.sqrt(stat)  # (the start from the stationary law)
                out[:, j] += lfilter([1.0], [1.0, -a], e)
    return out


def synthesize(model="single", overrides=None, effects=(), duration=7200.0, fs=25.0, seed=1,
               force_asd=DEFAULT_FORCE_ASD, sensor_asd=DEFAULT_SENSOR_ASD, drift_asd=None, red_hz=(),
               red_asd=()) -> Synthetic:
    """Simulate ``duration`` [s] at ``fs`` [Hz] of the model with the given parameters and effects,
    excited by white force/torque noise and observed with white sensor noise (reproducible by seed),
    plus, where given, drifts and Ornstein-Uhlenbeck readout noise (module docstring).

    Parameters
    ----------
    drift_asd : sequence of 6 float, optional
        One-sided ASD of each channel's drift rate [unit/s/sqrt(Hz)] (0: no drift).
    red_hz : sequence of float
        Corner frequencies [Hz] of the Ornstein-Uhlenbeck readout noise.
    red_asd : sequence of sequences of 6 float
        Per corner, each channel's ASD below it [unit/sqrt(Hz)].

    Raises
    ------
    ParameterError
        An argument out of its range (:func:`check_arguments`, :func:`check_readout`) or values that
        make the model singular.
    """
    n = check_arguments(duration, fs, seed, force_asd, sensor_asd)
    drift, corners, levels = check_readout(drift_asd, red_hz, red_asd)
    values = Values(model, dict(overrides or {}), extra=tuple(r for e in effects for r in e.params))
    lin = assemble(model, values, effects)
    A, B, C, _ = lin.state_space()
    T = 1.0 / fs
    phi, _ = zoh(A, B, T)
    W = np.diag(np.asarray(force_asd, float) ** 2 / 2.0)
    Q = process_noise(A, B, W, T)
    try:
        L = cholesky(Q, lower=True)  # definite when the noise reaches every coordinate
    except np.linalg.LinAlgError:
        # a force or torque set to zero leaves Q semidefinite: its symmetric square root instead
        # (only then, so that the records of every other setting stay the same draw for draw)
        w, U = np.linalg.eigh(Q)
        L = U * np.sqrt(np.clip(w, 0.0, None))
    rng = np.random.default_rng(seed)
    kicks = rng.standard_normal((n, A.shape[0])) @ L.T
    # an undamped model has no stationary state: start from the *_start parameters (rest by
    # default) and let the noise build the motion
    x = initial_state(lin, values.values)
    states = np.empty((n, A.shape[0]))
    for k in range(n):
        states[k] = x
        x = phi @ x + kicks[k]
    sigma = np.asarray(sensor_asd, float) * np.sqrt(fs / 2.0)
    out = states @ C.T + rng.standard_normal((n, C.shape[0])) * sigma
    if np.any(drift > 0) or np.any(levels > 0):
        out += readout_noise(n, fs, seed, drift, corners, levels)
    return Synthetic(np.arange(n) * T, out, seed, dict(overrides or {}))


def as_measurement(syn: Synthetic, channels=OUTPUTS, path="<synthetic>"):
    """The record as a :class:`~peterfmu.measurement.Measurement` (only ``channels``)."""
    from .measurement import Measurement
    cols = {c: syn.outputs[:, OUTPUTS.index(c)] for c in OUTPUTS if c in channels}
    return Measurement(path, 1.0 / (syn.time[1] - syn.time[0]), float(syn.time[0]), cols, [(0, len(syn.time))])
