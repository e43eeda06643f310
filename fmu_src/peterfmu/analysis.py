"""Pure, scipy-like analysis functions (``x, fs, ...``) returning small result dataclasses."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import find_peaks


@dataclass
class Peaks:
    """Spectral peaks of a record.

    Attributes
    ----------
    frequencies_hz : ndarray
        Peak frequencies [Hz], strongest first.
    power : ndarray
        Periodogram value at each peak, summed over channels [unit^2/Hz].
    """

    frequencies_hz: np.ndarray
    power: np.ndarray


def periodogram_peaks(x, fs: float, n: int, fmin: float = 0.0, fmax: float | None = None,
                      pad: int = 8, min_rel_power: float = 1e-10) -> Peaks:
    """The ``n`` strongest peaks of the Hann-windowed, zero-padded periodogram.

    Parameters
    ----------
    x : array_like, shape (N,) or (N, channels)
        Samples at rate ``fs`` [Hz].
    n : int
        Number of peaks wanted.
    fmin, fmax : float
        Band searched [Hz] (fmax defaults to Nyquist).
    pad : int
        Zero-padding factor (finer grid for the initial guesses).
    min_rel_power : float
        Peaks below this fraction of the largest are ignored.
    """
    x = np.asarray(x, dtype=float)
    x = x[:, None] if x.ndim == 1 else x
    x = x - x.mean(axis=0)
    nfft = int(2 ** np.ceil(np.log2(len(x) * pad)))
    win = np.hanning(len(x))[:, None]
    spec = (np.abs(np.fft.rfft(x * win, nfft, axis=0)) ** 2).sum(axis=1)
    f = np.fft.rfftfreq(nfft, 1.0 / fs)
    band = (f >= fmin) & (f <= (fmax if fmax is not None else fs / 2))
    idx, _ = find_peaks(np.where(band, spec, 0.0))
    idx = idx[spec[idx] >= min_rel_power * spec[band].max()]
    idx = idx[np.argsort(spec[idx])[::-1][:n]]
    return Peaks(f[idx], spec[idx])


@dataclass
class SinusoidFit:
    """Least-squares fit of a sum of undamped sinusoids shared by all channels.

    Attributes
    ----------
    frequencies_hz : ndarray, shape (n,)
        Fitted frequencies [Hz], ascending.
    amplitudes : ndarray, shape (n, channels)
        Amplitude of each line in each channel [channel unit].
    phases : ndarray, shape (n, channels)
        Phase at t = 0 [rad] (cosine convention).
    residual_rms : float
        RMS of the residual over all samples and channels.
    signal_rms : float
        RMS of the record (for a relative figure).
    offset : ndarray, shape (channels,)
        Constant part of each channel (a static deflection).
    """

    frequencies_hz: np.ndarray
    amplitudes: np.ndarray
    phases: np.ndarray
    residual_rms: float
    signal_rms: float
    offset: np.ndarray

    def tilt_deg(self, k: int, ix: int = 0, iy: int = 1) -> float:
        """Direction of line ``k``'s motion in the (channel ix, channel iy) plane, degrees from ix
        towards iy in (-90, 90] (the Lissajous tilt of a linearly polarised line)."""
        ax, ay = self.amplitudes[k, ix], self.amplitudes[k, iy]
        same = np.cos(self.phases[k, iy] - self.phases[k, ix]) >= 0
        return float(np.degrees(np.arctan2(ay if same else -ay, ax)))


def _basis(f, t):
    arg = 2 * np.pi * np.outer(t, f)
    return np.hstack([np.cos(arg), np.sin(arg), np.ones((len(t), 1))])


def fit_sinusoids(x, fs: float, f_init, xtol: float = 1e-15, refine: bool = True) -> SinusoidFit:
    """Refine line frequencies by variable projection (amplitudes solved linearly).

    For noise-free output of an undamped linear model (exact ZOH stepping) the
    record *is* a sum of sinusoids, and this fit recovers the frequencies to
    round-off; ``f_init`` only has to lie within about a resolution bin 1/T.

    Parameters
    ----------
    x : array_like, shape (N,) or (N, channels)
    fs : float
        Sample rate [Hz].
    f_init : sequence of float
        Initial frequencies [Hz], e.g. from :func:`periodogram_peaks`.
    refine : bool
        False keeps the frequencies fixed (only amplitudes, phases and offsets are fitted): how well
        a given set of lines explains a record.
    """
    x = np.asarray(x, dtype=float)
    x = x[:, None] if x.ndim == 1 else x
    scale = np.abs(x).max(axis=0)
    scale[scale == 0] = 1.0
    xs = x / scale
    t = np.arange(len(x)) / fs
    f0 = np.sort(np.asarray(f_init, dtype=float))

    def residual(p):
        A = _basis(f0 * (1 + p), t)
        coef, *_ = np.linalg.lstsq(A, xs, rcond=None)
        return (xs - A @ coef).ravel()

    if refine:
        sol = least_squares(residual, np.zeros(len(f0)), method="lm", xtol=xtol, ftol=1e-15, gtol=1e-15,
                            x_scale=1.0 / (f0 * t[-1] * 2 * np.pi))
        f = f0 * (1 + sol.x)
    else:
        f = f0
    A = _basis(f, t)
    coef, *_ = np.linalg.lstsq(A, xs, rcond=None)
    n = len(f)
    c, s = coef[:n] * scale, coef[n:2 * n] * scale
    res = (xs - A @ coef) * scale
    order = np.argsort(f)
    return SinusoidFit(f[order], np.hypot(c, s)[order], np.arctan2(-s, c)[order],
                       float(np.sqrt(np.mean(res ** 2))), float(np.sqrt(np.mean(x ** 2))),
                       coef[2 * n] * scale)
