"""Welch cross-spectral matrices of a record: where its lines are, the error's bands, the plots.

``P_b = mean_s X_s(b) X_s(b)^H`` with the *unnormalised* DFT ``X(b) = sum_j w_j y_j exp(-2 pi i b j / L)``
of each Hann-windowed segment of L samples (50 % overlap), the channels divided by a scale. The
decisions (fits, likelihood ratios, sigmas) rest on the exact likelihood (:mod:`peterfmu.kalman`),
not on these.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

@dataclass
class Spectra:
    """Welch cross-spectral matrices of a record.

    Attributes
    ----------
    freqs : ndarray, shape (nb,)
        Bin frequencies [Hz] (bins ``first_bin`` ... of the segment DFT).
    P : ndarray, shape (nb, nc, nc)
        Averaged ``X X^H`` of the scaled channels (unnormalised DFT, scaled units^2).
    channels : tuple of str
        Channel names.
    scale : ndarray, shape (nc,)
        Channel scale [m or rad]: the data were divided by it.
    fs : float
        Sample rate [Hz].
    nperseg : int
        Segment length L [samples].
    nseg : int
        Number of averaged segments.
    nu : float
        Effective number of independent segments (Hann, 50 % overlap: Welch 1967).
    first_bin : int
        Index of ``freqs[0]`` in the segment DFT (the lowest bins, where a record's offset and drift
        leak, are left out).
    """

    freqs: np.ndarray
    P: np.ndarray
    channels: tuple
    scale: np.ndarray
    fs: float
    nperseg: int
    nseg: int
    nu: float
    first_bin: int

    @property
    def df(self) -> float:
        """Bin spacing [Hz]."""
        return self.fs / self.nperseg

    @property
    def window_power(self) -> float:
        """sum_j w_j^2 of the Hann window: white noise of variance v per sample gives E|X|^2 = v * this."""
        return 3.0 * self.nperseg / 8.0

    def psd(self, k: int) -> np.ndarray:
        """One-sided PSD of channel k in its own units [unit^2/Hz]."""
        return 2.0 * self.P[:, k, k].real * self.scale[k] ** 2 / (self.fs * self.window_power)


def apparent_hz(f, fs: float):
    """Where a line at ``f`` [Hz] stands in a record sampled at ``fs`` [Hz]: folded into [0, fs / 2]
    (a sampled sinusoid above the Nyquist frequency is indistinguishable from its alias)."""
    return np.abs((np.asarray(f, float) + fs / 2.0) % fs - fs / 2.0)


def segment_length(n_samples: int, min_segments: int = 8) -> int:
    """Longest even segment length giving ``min_segments`` Welch segments at 50 % overlap."""
    L = int(2 * n_samples / (min_segments + 1))
    return L - (L % 2)


def cross_spectra(x, fs: float, channels, segments=None, nperseg: int | None = None,
                  min_segments: int = 8, first_bin: int = 2, scale=None) -> Spectra:
    """Welch cross-spectral matrices of ``x`` (shape (N, nc)) sampled at ``fs`` [Hz].

    Parameters
    ----------
    segments : list of (start, stop), optional
        Stretches without gaps; Welch segments never cross a gap.
    nperseg : int, optional
        Segment length (default :func:`segment_length` of the longest stretch).
    first_bin : int
        Lowest DFT bin kept (the record's mean leaks into bins 0 and 1 of the Hann window).
    scale : array_like, optional
        Channel scale (default: each channel's standard deviation).
    """
    x = np.asarray(x, dtype=float)
    n, nc = x.shape
    segments = segments or [(0, n)]
    longest = max(b - a for a, b in segments)
    L = nperseg or segment_length(longest, min_segments)
    if L < 16:
        raise ValueError(f"segment length {L} samples is too short for a spectrum")
    scale = np.asarray(scale if scale is not None else np.nanstd(x, axis=0), dtype=float)
    scale = np.where(scale > 0, scale, 1.0)
    w = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(L) / L)
    starts = [s for a, b in segments for s in range(a, b - L + 1, L // 2)]
    if not starts:
        raise ValueError(f"no stretch holds one segment of {L} samples")
    nb = L // 2 + 1 - first_bin
    P = np.zeros((nb, nc, nc), dtype=complex)
    for k, s in enumerate(starts):
        seg = x[s:s + L] / scale
        X = np.fft.rfft((seg - seg.mean(axis=0)) * w[:, None], axis=0)[first_bin:]
        P += X[:, :, None] * X[:, None, :].conj()
    P /= len(starts)
    nu = len(starts) / (1.0 + 2.0 * 0.167 ** 2 * (1.0 - 1.0 / len(starts)))
    freqs = (np.arange(nb) + first_bin) * fs / L
    return Spectra(freqs, P, tuple(channels), scale, fs, L, len(starts), nu, first_bin)
