"""Cross-spectral matrices of a record and the model's expected ones (issue #5, comparison).

Data side: Welch averages of Hann-windowed DFTs, ``P_b = mean_s X_s(b) X_s(b)^H`` with the
*unnormalised* DFT ``X(b) = sum_j w_j y_j exp(-2 pi i b j / L)`` of each segment of L samples (50 %
overlap), channels divided by a fixed scale so that all are of order one.

Model side, exact for a finite segment (no stationarity assumed): each mode of the linear model is a
complex coordinate ``a`` with pole ``mu = exp(lambda / fs)`` seen in the channels as ``c a + conj(c a)``.
Within a segment, ``a_j = mu^j a_0 + sum_{i<j} mu^(j-1-i) e_i``: what the mode carried into the
segment (variance ``p``) ringing down, plus what the white excitation adds during it (innovation
variance ``s2`` per sample). The expected periodogram of that mode is then

    E|X(b)|^2 = p |D(z)|^2 + s2 R(z),    z = mu exp(-2 pi i b / L),

with D the windowed ringdown and R the windowed driven response, both closed-form geometric sums
(the Hann window is three complex exponentials). For an undamped mode (|mu| = 1) this is the honest
finite-record spectrum: a window-kernel line of free power plus the response to the excitation, no
singularity and no need for a spurious damping. For a damped mode with ``p = s2 / (1 - |mu|^2)`` it is
the stationary expected periodogram (the Lorentzian seen through the window's kernel).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import fastlik

HANN_C = np.array([-0.25, 0.5, -0.25])
"""Periodic Hann window as three exponentials: w_j = sum_k c_k exp(2 pi i k j / L), k = -1, 0, 1."""
HANN_K = np.array([-1.0, 0.0, 1.0])
RINGING_HALF_BINS = 4
"""Half-width [bins] of the band about a bin whose power per segment :attr:`Spectra.ringing` compares."""
ENBW_BINS = 1.5
"""Equivalent noise bandwidth of the Hann window [bins]: neighbouring bins are not independent."""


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
    ringing : ndarray, shape (nb,), optional
        Per bin, the largest ratio over the channels of one segment's power within
        :data:`RINGING_HALF_BINS` bins of it to the median segment's: about 1 where the record is
        stationary, large where a line rings down or is kicked in one or two segments
        (:meth:`peterfmu.likelihood.Whittle.stationary`). None with fewer than 3 segments.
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
    ringing: np.ndarray = None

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
    power = np.empty((len(starts), nb, nc), np.float32)  # per segment, bin and channel
    for k, s in enumerate(starts):
        seg = x[s:s + L] / scale
        X = np.fft.rfft((seg - seg.mean(axis=0)) * w[:, None], axis=0)[first_bin:]
        P += X[:, :, None] * X[:, None, :].conj()
        power[k] = np.abs(X) ** 2
    P /= len(starts)
    nu = len(starts) / (1.0 + 2.0 * 0.167 ** 2 * (1.0 - 1.0 / len(starts)))
    freqs = (np.arange(nb) + first_bin) * fs / L
    return Spectra(freqs, P, tuple(channels), scale, fs, L, len(starts), nu, first_bin, _ringing(power))


def _ringing(power):
    """:attr:`Spectra.ringing` from the per-segment powers (nseg, nb, nc), a channel at a time (a
    day at 25 Hz: 95 segments of 22 500 bins)."""
    if len(power) < 3:
        return None
    nseg, nb, nc = power.shape
    h = RINGING_HALF_BINS
    lo, hi = np.clip(np.arange(nb) - h, 0, nb), np.clip(np.arange(nb) + h + 1, 0, nb)
    out = np.zeros(nb)
    for c in range(nc):
        cum = np.zeros((nseg, nb + 1))
        np.cumsum(power[:, :, c], axis=1, dtype=float, out=cum[:, 1:])
        band = cum[:, hi] - cum[:, lo]                                # (nseg, nb)
        med = np.median(band, axis=0)
        out = np.maximum(out, band.max(axis=0) / np.where(med > 0, med, np.inf))
    return out


def _geo(r, r_last, L):
    """sum_{m=1}^{L-1} r^m, given r_last = r^(L-1)."""
    one = np.abs(1.0 - r) < 1e-13
    return np.where(one, L - 1.0, r * (1.0 - r_last) / np.where(one, 1.0, 1.0 - r))


def _hann_terms(z, L):
    theta = np.exp(2j * np.pi * HANN_K / L)
    den = 1.0 - z[..., None] * theta
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)  # a pole exactly on a bin: step off by round-off
    A = HANN_C / den
    return A, A.sum(axis=-1), theta


def _driven(z1, z1_last, z2, z2_last, L, hann):
    """sum_{n=1}^{L-1} H_n(z1) conj(H_n(z2)), H_n(z) = sum_{s>=0} w_{n+s} z^s (the windowed response,
    at the end of the segment, to a unit innovation entering after sample n-1); z_last = z^(L-1).
    Powers of z theta_k reduce to z^(L-1) theta_k^-1 because theta_k^L = 1. ``hann``: the
    :func:`_hann_terms` of z1 and of z2."""
    (A1, S1, theta), (A2, S2, _) = hann
    t1 = L * np.sum(A1 * A2.conj(), axis=-1) - S1 * S2.conj()
    t2 = S2.conj() * np.sum(A1 * _geo((z2[..., None] * theta).conj(), (z2_last[..., None] / theta).conj(), L), axis=-1)
    if z1 is z2 and z1_last is z2_last:  # |H_n(z)|^2: the third term is the second's conjugate
        t3 = t2.conj()
    else:
        t3 = S1 * np.sum(A2 * _geo((z1[..., None] * theta).conj(), (z1_last[..., None] / theta).conj(), L),
                         axis=-1).conj()
    t4 = S1 * S2.conj() * _geo(z1 * z2.conj(), z1_last * z2_last.conj(), L)
    return t1 - t2 - t3 + t4


@dataclass
class Kernels:
    """Expected windowed periodogram terms of modes at some bins, each (nb, m).

    ``ringdown``/``ringdown_image``: |D|^2 of the mode and of its mirror (negative-frequency) pole per
    unit carried-in power; ``driven``/``driven_image``: per unit innovation variance; ``cross``: the
    driven mode-mirror cross term E[A conj(B)] per unit E[e^2] (a real force drives both poles
    coherently, which shapes the tails); ``ringdown_cross``: D(z) conj(D(z_image)), the same for the
    carried-in oscillation per unit mean a_0^2 over the segments (not zero when the segments catch
    a coherent oscillation at related phases; it matters for lines a few bins from 0 Hz);
    ``amplitude``/``amplitude_image``: D(z) itself (complex) for the mode and its mirror pole, for
    the carried-in cross power of modes closer than the window can resolve.
    """

    ringdown: np.ndarray
    ringdown_image: np.ndarray
    driven: np.ndarray
    driven_image: np.ndarray
    cross: np.ndarray
    ringdown_cross: np.ndarray
    amplitude: np.ndarray
    amplitude_image: np.ndarray


NEAR_BIN = 1e-2
"""Half-width [bins] around a removable singularity of the closed forms (a nearly undamped pole
within NEAR_BIN of a bin or of its Hann neighbours), where their round-off (~1e-12 / offset^2 of the
line's peak) would grow without bound: there the kernels are the cubic Lagrange interpolation
between the pole shifted to -2, -1, +1, +2 NEAR_BIN (interpolation error ~NEAR_BIN^4; both ~1e-7 of
the peak, tested against the direct sums)."""
_NODES = np.array([-2.0, -1.0, 1.0, 2.0])


def mode_kernels(mu, bins, L: int) -> Kernels:
    """Expected windowed periodogram of modes with discrete-time poles ``mu`` (|mu| <= 1, shape (m,))
    at DFT ``bins`` (shape (nb,), may be fractional) of segments of ``L`` samples (Hann window)."""
    mu = np.atleast_1d(np.asarray(mu, dtype=complex))
    b = np.asarray(bins, float)[:, None]
    mu2 = np.broadcast_to(mu[None, :], (len(b), len(mu)))
    # signed distance [bins] of each pole to the nearest singular bin; only a nearly undamped pole
    # comes close to one (|1 - z theta_k| >= 1 - |mu|)
    u = np.angle(mu2) * L / (2 * np.pi) - b
    off = u - np.round(u)
    near = (np.abs(off) < NEAR_BIN) & ((1.0 - np.abs(mu2)) * L < 2 * np.pi * NEAR_BIN)
    out = _kernels(mu2, b, L)
    cols = np.flatnonzero(near.any(axis=0))
    if len(cols) == 0:
        return out
    m, o, nr = mu2[:, cols], off[:, cols] / NEAR_BIN, near[:, cols]
    acc = None
    for k, node in enumerate(_NODES):
        others = np.delete(_NODES, k)
        weight = np.prod([(o - x) / (node - x) for x in others], axis=0)
        ker = _kernels(m * np.exp(2j * np.pi * NEAR_BIN * (node - o) / L), b, L)
        terms = [weight * v for v in vars(ker).values()]
        acc = terms if acc is None else [a_ + t_ for a_, t_ in zip(acc, terms)]
    for name, interp in zip(vars(out), acc):
        arr = getattr(out, name)
        arr[:, cols] = np.where(nr, interp, arr[:, cols])
    return out


def _kernels(mu, b, L: int) -> Kernels:
    """:func:`mode_kernels` in closed form for poles ``mu`` of shape (nb, m) at bins ``b`` (nb, 1):
    in C (``native/kernels.c``, through :func:`peterfmu.fastlik.kernels`) where it compiles, else
    :func:`_kernels_numpy`."""
    out = fastlik.kernels(mu, np.ravel(b), L)
    return _kernels_numpy(mu, b, L) if out is None else Kernels(*out)


def _kernels_numpy(mu, b, L: int) -> Kernels:
    """:func:`_kernels` in numpy (the reference the C code is tested against)."""
    rot = np.exp(-2j * np.pi * b / L)
    rot_last = np.exp(-2j * np.pi * b * ((L - 1) / L))  # = exp(2 pi i b / L) for integer bins
    z1, z2 = mu * rot, mu.conj() * rot
    l1, l2 = mu ** (L - 1) * rot_last, mu.conj() ** (L - 1) * rot_last
    h1, h2 = _hann_terms(z1, L), _hann_terms(z2, L)
    amp = [(1.0 - z * zl) * h[1] for z, zl, h in ((z1, l1, h1), (z2, l2, h2))]
    ring = [np.abs(a) ** 2 for a in amp]
    d1 = np.maximum(_driven(z1, l1, z1, l1, L, (h1, h1)).real, 0.0)
    d2 = np.maximum(_driven(z2, l2, z2, l2, L, (h2, h2)).real, 0.0)
    cross = within_cauchy_schwarz(_driven(z1, l1, z2, l2, L, (h1, h2)), d1, d2)
    return Kernels(ring[0], ring[1], d1, d2, cross, amp[0] * amp[1].conj(), amp[0], amp[1])


def within_cauchy_schwarz(cross, d1, d2):
    """``cross`` shortened where |cross|^2 > d1 d2: that bound holds exactly for the cross term of
    two driven kernels d1, d2; kept against round-off (S stays definite)."""
    bound = np.sqrt(d1 * d2)
    return np.where(np.abs(cross) > bound, cross / np.maximum(np.abs(cross), 1e-300) * bound, cross)
