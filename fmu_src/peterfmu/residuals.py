"""Where a fitted model fails: its innovations, their spectra, the error a user watches.

Under the model the innovations of the Kalman filter, each channel's divided by its own standard
deviation, are white with unit variance (:func:`peterfmu.kalman.innovations`). What the model does
not explain stays in them: a line it lacks, misplaces, makes too narrow or puts in the wrong
channel is a line in their spectrum. So:

* the innovations' Welch spectrum, divided by that of white unit-variance innovations, is a ratio
  ``P_b`` per bin and channel, about 1 under the model; its deviance ``d_b = P_b - 1 - ln P_b``
  (>= 0, zero at 1, growing for too much power and for too little) has the expectation
  ``E[d] = ln nu - psi(nu)`` for a Welch estimate of ``nu`` effective segments (Gamma(nu, 1/nu)
  scatter), so ``d_b / E[d]`` is about 1 where the model explains the record to its noise;
* the **error of a line** of the record is the mean of ``d_b / E[d]`` over a band about the line
  (``max(3 bins, 1.5 FWHM)`` either side) and over the channels; the **continuum error** the same
  over every bin outside the lines' bands; the **error** the mean of the lines' errors and the
  continuum's. The bands come from the record's lines (:func:`peterfmu.lines.find_lines` on the
  record's spectra), so every model is scored on the same bins;
* **unexplained** lines are the record's lines whose error in some channel stands out (beyond
  five standard deviations of its scatter under the model, ``sqrt(2 / n)`` for ``n`` independent
  bins) and the lines of the innovations' own spectra (lines the model adds that the record lacks);
* **whiteness**: the Ljung-Box statistic of each channel's innovations (lags 1-20) and its p-value.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from . import kalman
from .lines import find_lines
from .spectral import cross_spectra

UNEXPLAINED_SIGMA = 5.0
"""How far (in standard deviations of its scatter under the model) a line's error in a channel must
stand above 1 to count as unexplained there."""
LB_LAGS = 20
"""Lags of the Ljung-Box whiteness statistic."""


@dataclass
class LineError:
    """One line of the record and how the model explains it."""

    frequency_hz: float
    channels: list
    band_hz: tuple
    error: float
    by_channel: dict

    def as_dict(self):
        return {"frequency_hz": self.frequency_hz, "channels": self.channels, "band_hz": list(self.band_hz),
                "error": self.error, "by_channel": self.by_channel}


@dataclass
class Comparison:
    """A fitted model against its record (see the module docstring).

    Attributes
    ----------
    fit : ExactFit
    error : float
    continuum : float
        The error outside the lines' bands.
    lines : list of LineError
    by_channel : dict
        Per channel, the mean of its line errors and its continuum error.
    whiteness : dict
        Per channel, {"ljung_box": Q, "p_value": p, "variance": innovation variance}.
    unexplained : list of dict
        {"frequency_hz", "channels", "kind"}: ``kind`` "in the record" or "added by the model".
    modes : list of dict
        The model's modes (frequency [Hz], name).
    """

    fit: object
    error: float
    continuum: float
    lines: list
    by_channel: dict
    whiteness: dict
    unexplained: list
    modes: list = field(default_factory=list)
    spectra: object = field(default=None, repr=False)
    offsets: np.ndarray | None = field(default=None, repr=False)

    def as_json(self):
        return {"error": self.error, "continuum_error": self.continuum, "by_channel": self.by_channel,
                "lines": [ln.as_dict() for ln in self.lines], "whiteness": self.whiteness,
                "unexplained": self.unexplained, "modes": self.modes}


def ljung_box(e, lags: int = LB_LAGS):
    """Ljung-Box statistic Q of the series ``e`` (NaN skipped as gaps: lag products across them
    dropped) and its chi-square p-value with ``lags`` degrees of freedom; NaN for a series with
    fewer than ``lags + 2`` samples (a channel whose innovations are all missing)."""
    e = np.asarray(e, float)
    ok = np.isfinite(e)
    if ok.sum() < lags + 2:
        return float("nan"), float("nan")
    x = np.where(ok, e - np.nanmean(e), 0.0)
    n = int(ok.sum())
    c0 = float(np.sum(x * x)) / n
    q = 0.0
    for k in range(1, lags + 1):
        pairs = ok[k:] & ok[:-k]
        npairs = int(pairs.sum())
        if npairs < 2:
            continue
        rk = float(np.sum(x[k:] * x[:-k])) / (n * c0)
        q += rk * rk / (n - k)
    q *= n * (n + 2)
    return q, float(chi2.sf(q, lags))


def deviance_ratio(power, nu: float):
    """``d / E[d]`` per bin for power ratios ``power`` of a Welch estimate of ``nu`` effective
    segments (module docstring)."""
    from scipy.special import digamma
    p = np.maximum(np.asarray(power, float), 1e-300)
    return (p - 1.0 - np.log(p)) / (np.log(nu) - digamma(nu))


def bands(record_spectra, lines):
    """Each line's band (lo, hi) [Hz] about it: ``max(3 bins, 1.5 FWHM)`` either side."""
    df = record_spectra.df
    return [(ln.frequency_hz - max(3 * df, 1.5 * ln.fwhm_hz), ln.frequency_hz + max(3 * df, 1.5 * ln.fwhm_hz))
            for ln in lines]


def compare_fit(problem, fit) -> Comparison:
    """The fitted model ``fit`` (:class:`peterfmu.exact.ExactFit`) of ``problem`` against its record."""
    sysd = problem.system(fit.effects, fit.parameters, fit.levels)
    innov, offsets, _ = kalman.innovations(problem.y, sysd)
    rec = problem.spectra
    sp = cross_spectra(np.nan_to_num(innov), problem.fs, problem.channels, segments=problem.m.segments,
                       nperseg=rec.nperseg, scale=np.ones(len(problem.channels)))
    white = 3.0 * sp.nperseg / 8.0  # E|X|^2 of unit white noise through the Hann window
    power = np.einsum("bii->bi", sp.P).real / white
    dev = deviance_ratio(power, sp.nu)
    record_lines = problem.lines
    inband = np.zeros(len(sp.freqs), bool)
    out_lines = []
    unexplained = []
    for ln, (lo, hi) in zip(record_lines, bands(rec, record_lines)):
        sel = (sp.freqs >= lo) & (sp.freqs <= hi)
        if not sel.any():
            continue
        inband |= sel
        per = {c: float(np.mean(dev[sel, j])) for j, c in enumerate(problem.channels)}
        err = float(np.mean(list(per.values())))
        out_lines.append(LineError(ln.frequency_hz, list(ln.channels), (float(lo), float(hi)), err, per))
        sig = np.sqrt(2.0 / max(int(sel.sum()) / 1.5, 1.0))  # neighbouring Hann bins are not independent
        bad = [c for c, v in per.items() if v > 1.0 + UNEXPLAINED_SIGMA * sig]
        if bad:
            unexplained.append({"frequency_hz": ln.frequency_hz, "channels": bad, "kind": "in the record"})
    rest = ~inband
    cont = float(np.mean(dev[rest])) if rest.any() else 1.0
    error = float(np.mean([ln.error for ln in out_lines] + [cont]))
    by_channel = {}
    for j, c in enumerate(problem.channels):
        vals = [ln.by_channel[c] for ln in out_lines] + ([float(np.mean(dev[rest, j]))] if rest.any() else [])
        by_channel[c] = float(np.mean(vals))
    # lines of the innovations themselves that no record line accounts for (the model adds them)
    for ln in find_lines(sp):
        if any(lo <= ln.frequency_hz <= hi for lo, hi in bands(rec, record_lines)):
            continue
        sig = np.sqrt(2.0 / 2.0)
        chans = [c for c in ln.channels
                 if np.mean(dev[max(ln.bin - 2, 0):ln.bin + 3, problem.channels.index(c)]) > 1.0 + UNEXPLAINED_SIGMA * sig]
        if chans:
            unexplained.append({"frequency_hz": ln.frequency_hz, "channels": chans, "kind": "added by the model"})
    whiteness = {}
    for j, c in enumerate(problem.channels):
        q, pval = ljung_box(innov[:, j])
        seen = np.isfinite(innov[:, j])
        whiteness[c] = {"ljung_box": q, "p_value": pval,
                        "variance": float(np.var(innov[seen, j])) if seen.any() else float("nan")}
    from .modes import normal_modes
    try:
        mm = normal_modes(problem.linear(fit.effects, fit.parameters))
        modes = [{"frequency_hz": float(m.frequency_hz), "name": m.name} for m in mm]
    except Exception:  # noqa: BLE001 (the table is information only)
        modes = []
    unexplained.sort(key=lambda u: u["frequency_hz"])
    return Comparison(fit, error, cont, out_lines, by_channel, whiteness, unexplained, modes, sp, offsets)
