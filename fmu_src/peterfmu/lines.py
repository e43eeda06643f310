"""Lines in a record's spectra: where they are, how wide, in which channels ("where it fails", the
error's bands, start values). Pure functions of :class:`~peterfmu.spectral.Spectra`."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.signal import find_peaks


PROMINENCE = 10.0
"""A line must rise this factor above the valleys around it (noise scatter of a Welch estimate
with nu ~ 8 stays below ~3)."""
CHANNEL_CONTRAST = 10.0
"""A channel has the line when its auto-spectrum at the line exceeds the channel's local continuum
(median 5 to 25 bins away) by this factor."""


@dataclass
class Line:
    """One spectral line of a record.

    Attributes
    ----------
    frequency_hz : float
        Peak frequency [Hz] (quadratic interpolation of the log power over three bins).
    sigma_hz : float
        Its 1-sigma uncertainty [Hz] (the larger of the sinusoid Cramer-Rao bound and the scatter
        of a Welch peak, half-width / sqrt(nu)).
    fwhm_hz : float
        Full width at half maximum [Hz] (the Hann window alone gives 1.44 bins).
    bin : int
        Index of the peak bin in the spectra.
    channels : list of str
        Channels that show the line.
    contrast : dict
        Per channel, line power over local continuum at the peak bin.
    """

    frequency_hz: float
    sigma_hz: float
    fwhm_hz: float
    bin: int
    channels: list
    contrast: dict = field(default_factory=dict)

    def as_dict(self):
        return asdict(self)


def noise_floor(spectra, quantile: float = 0.1) -> np.ndarray:
    """Per-channel white-noise level [scaled units^2 per bin of E|X|^2] from the quietest bins: the
    ``quantile`` of the auto-spectra divided by that quantile of their Gamma(nu, 1/nu) scatter
    (assumes that at least that share of the band is sensor noise)."""
    from scipy.stats import gamma
    diag = np.einsum("bii->bi", spectra.P).real
    return np.quantile(diag, quantile, axis=0) / gamma.ppf(quantile, spectra.nu, scale=1.0 / spectra.nu)


def _interp_peak(y, k):
    """Fractional offset of the maximum of y around index k (parabola through log y)."""
    if k <= 0 or k >= len(y) - 1:
        return 0.0
    a, b, c = np.log(np.maximum(y[k - 1:k + 2], 1e-300))
    den = a - 2 * b + c
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < 0 else 0.0


def _fwhm_bins(y, k):
    half = y[k] / 2.0
    left = k
    while left > 0 and y[left] > half:
        left -= 1
    right = k
    while right < len(y) - 1 and y[right] > half:
        right += 1
    fl = left + (half - y[left]) / (y[left + 1] - y[left]) if y[left] <= half else float(left)
    fr = right - (half - y[right]) / (y[right - 1] - y[right]) if y[right] <= half else float(right)
    return float(fr - fl)


def peak_shape(trace, k):
    """(fractional peak position, FWHM in bins) of ``trace`` near bin k (for data and model alike)."""
    trace = np.asarray(trace, float)
    lo = max(k - 2, 0)
    j = lo + int(np.argmax(trace[lo:k + 3]))
    return j + _interp_peak(trace, j), _fwhm_bins(trace, j)


def local_continuum(diag, k, inner=5, outer=25):
    """Median of each channel's auto-spectrum 5 to 25 bins from bin k (shape (nc,))."""
    idx = np.r_[max(k - outer, 0):max(k - inner, 0), k + inner + 1:min(k + outer + 1, len(diag))]
    return np.median(diag[idx], axis=0) if len(idx) else diag[k]


def find_lines(spectra, fmin: float = 0.0, fmax: float | None = None) -> list[Line]:
    """Lines of ``spectra``: prominent local maxima of the noise-normalised power summed over
    channels, with the window's sidelobes (Hann envelope 1/(pi d (d^2 - 1))^2) of stronger lines
    rejected, lowest frequency first."""
    diag = np.einsum("bii->bi", spectra.P).real
    floor = noise_floor(spectra)
    total = np.mean(diag / floor, axis=1)
    band = (spectra.freqs >= fmin) & (spectra.freqs <= (fmax if fmax is not None else spectra.fs / 2))
    logt = np.log(np.where(band, total, 1e-300))
    # a leading floor value lets the lowest bin be a peak (a slow torsion line at the band's edge)
    idx, props = find_peaks(np.r_[0.0, logt], prominence=np.log(PROMINENCE), height=np.log(PROMINENCE))
    idx = idx - 1
    order = idx[np.argsort(total[idx])[::-1]]
    kept = []
    for k in order:
        leak = False
        for j in kept:
            d = abs(k - j)
            if 1.5 <= d <= 40:
                env = 1.0 / (np.pi * d * (d * d - 1.0)) ** 2
                if total[k] < 30.0 * env * total[j]:
                    leak = True
                    break
        if not leak:
            kept.append(k)
    lines = []
    df = spectra.df
    for k in sorted(kept):
        pos, fwhm = peak_shape(total, k)
        cont = local_continuum(diag, k)
        contrast = diag[k] / np.maximum(cont, 1e-300)
        chans = [c for c, r in zip(spectra.channels, contrast) if r > CHANNEL_CONTRAST]
        if not chans:
            continue
        snr = max(float(np.max(diag[k] / floor)), 1.0)
        crb = 1.0 / (np.pi * np.sqrt(2.0 * snr * spectra.nseg))
        sigma_bins = max(crb, 0.5 * fwhm / np.sqrt(spectra.nu))
        lines.append(Line(float((pos + spectra.first_bin) * df), float(sigma_bins * df), float(fwhm * df), int(k),
                          chans, {c: float(r) for c, r in zip(spectra.channels, contrast)}))
    return lines
