"""The model's expected cross-spectral matrices and their Whittle likelihood against a record's.

The excitation of a pendulum record is unknown, so the model carries nuisance parameters: per mode
the power it brought into each Welch segment (``p``) and the white excitation it receives during
it (``s2``, the modal projection of white forces and torques on its coordinates), and per channel a
white sensor noise. Everything physical (frequencies, widths, which channels see a mode and with
what phase) comes from the linear model through its poles and readout vectors (see
:mod:`peterfmu.spectral` for the line shapes).

Likelihood: the Welch matrix of nu effective segments is complex Wishart about the expected one,

    l = -(nu / c) sum_b [log det S_b + tr(S_b^-1 P_b)],

with c = 1.94 the variance inflation from neighbouring Hann bins being correlated (lag-1 and
lag-2 correlations 4/9 and 1/36 of the periodogram ordinates), so that likelihood ratios count
independent information only (the LTPDA frequency-domain likelihood, Whittle 1953).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize
from scipy.special import digamma

from .spectral import Spectra, mode_kernels

BIN_CORRELATION = 1.0 + 2.0 * (4.0 / 9.0 + 1.0 / 36.0)
"""Variance inflation of sums over neighbouring Hann bins (see the module docstring)."""
LOG_FLOOR = -60.0
"""Lowest log power of a mode's nuisance (a mode with no line in the data goes there)."""


@dataclass
class Modal:
    """The physical content of a linear model as the spectra see it.

    Attributes
    ----------
    freqs_hz : ndarray, shape (m,)
        Mode frequencies [Hz] (positive imaginary parts of the poles / 2 pi).
    poles : ndarray, shape (m,)
        Discrete-time poles exp(lambda / fs).
    vectors : ndarray, shape (nc, m)
        Readout of each mode in the scaled channels, unit norm (complex: phases between channels).
    kappa : ndarray, shape (m,)
        E[e^2] / E|e|^2 of each mode's innovation from white forces and torques (|kappa| = 1 for an
        undamped mode: every input reaches it with the same phase).
    """

    freqs_hz: np.ndarray
    poles: np.ndarray
    vectors: np.ndarray
    kappa: np.ndarray


def modal(lin, spectra: Spectra, channel_index) -> Modal:
    """Poles and readout vectors of ``lin`` for the channels of ``spectra``."""
    A, B, C, _ = lin.state_space()
    lam, V = np.linalg.eig(A)
    keep = np.flatnonzero(lam.imag > 0)
    keep = keep[np.argsort(lam[keep].imag)]
    drive = np.linalg.solve(V, B / np.abs(B).max(axis=0))[keep]  # modal innovation per unit input
    kappa = np.sum(drive ** 2, axis=1) / np.sum(np.abs(drive) ** 2, axis=1)
    lam, V = lam[keep], V[:, keep]
    c = (C[channel_index] @ V) / spectra.scale[:, None]
    norm = np.linalg.norm(c, axis=0)
    c = c / np.where(norm > 0, norm, 1.0)
    return Modal(lam.imag / (2 * np.pi), np.exp(lam / spectra.fs), c, kappa)


@dataclass
class NuisanceFit:
    """Fitted nuisance parameters and the likelihood they reach.

    Attributes
    ----------
    loglike : float
        Maximised log-likelihood (correlation-corrected, see the module docstring).
    log_p, log_s2 : ndarray, shape (m,)
        Natural logs of each mode's carried-in power and its per-sample excitation (scaled units).
    log_noise : ndarray, shape (nc,)
        Natural logs of the sensor noise variance per sample (scaled units).
    phase : ndarray, shape (2, m)
        (u, v) of each mode's coherent carried-in part, mean a_0^2 = p (u + i v) / sqrt(1 + u^2 + v^2).
    """

    loglike: float
    log_p: np.ndarray
    log_s2: np.ndarray
    log_noise: np.ndarray
    phase: np.ndarray


class Whittle:
    """Whittle likelihood of a record's Welch matrices under a linear model.

    Parameters
    ----------
    spectra : Spectra
        The record's cross-spectral matrices.
    active : ndarray of bool, shape (nb,)
        Bins where the model's lines are evaluated; elsewhere the model is the sensor noise alone
        (their sums enter in closed form).
    """

    def __init__(self, spectra: Spectra, active):
        self.s = spectra
        self.active = np.asarray(active, bool)
        self.bins = (np.flatnonzero(self.active) + spectra.first_bin).astype(float)
        self.P = spectra.P[self.active]
        self.weight = spectra.nu / BIN_CORRELATION
        rest = spectra.P[~self.active]
        self.n_rest = len(rest)
        self.rest_diag = np.einsum("bii->i", rest).real if len(rest) else np.zeros(len(spectra.channels))
        self.wp = spectra.window_power
        self.floor = noise_floor(spectra)  # for the cold starts (once, not per fit: a quantile over all bins)
        self.trace = np.einsum("bii->b", self.P).real

    def kernels(self, m: Modal):
        """Line-shape kernels of each mode at the active bins."""
        return mode_kernels(m.poles, self.bins, self.s.nperseg)

    @staticmethod
    def _outer(m: Modal):
        """Flattened channel patterns (m, nc*nc): c c^H, conj(c) c^T and c c^T of each mode."""
        c = m.vectors.T
        return (np.einsum("mi,mj->mij", c, c.conj()).reshape(len(c), -1),
                np.einsum("mi,mj->mij", c.conj(), c).reshape(len(c), -1),
                np.einsum("mi,mj->mij", c, c).reshape(len(c), -1))

    def expected(self, m: Modal, ker, log_p, log_s2, log_noise, outer=None, phase=None):
        """Expected Welch matrices S_b at the bins of ``ker``: per mode, carried-in power and
        excitation through the line shapes, into the channels by the mode's readout vector c
        (c c^H for the mode, its conjugate for the mirror pole, c c^T for their coherent part),
        plus white sensor noise."""
        o1, o2, o3 = outer or self._outer(m)
        p, s2 = np.exp(log_p), np.exp(log_s2)
        e1 = ker.ringdown * p + ker.driven * s2
        e2 = ker.ringdown_image * p + ker.driven_image * s2
        x = ker.cross * (m.kappa * s2)
        if phase is not None:  # mean a_0^2 of the carried-in oscillation: r = p (u + i v) / sqrt(1 + u^2 + v^2)
            x = x + ker.ringdown_cross * _coherent(p, phase)[0]
        nc = m.vectors.shape[0]
        X = (x @ o3).reshape(-1, nc, nc)
        S = (e1 @ o1 + e2 @ o2).reshape(-1, nc, nc) + X + X.conj().transpose(0, 2, 1)
        idx = np.arange(nc)
        S[:, idx, idx] += np.exp(log_noise) * self.wp
        return S

    def loglike(self, m: Modal, ker, log_p, log_s2, log_noise, grad=False, outer=None, phase=None):
        """Log-likelihood (and its gradient in the log nuisance parameters, then ``phase``)."""
        outer = outer or self._outer(m)
        S = self.expected(m, ker, log_p, log_s2, log_noise, outer, phase)
        L = np.linalg.cholesky(S)
        logdet = 2.0 * np.sum(np.log(np.abs(np.einsum("bii->bi", L))), axis=1)
        Sinv = np.linalg.inv(S)
        quad = np.sum(Sinv * self.P.transpose(0, 2, 1), axis=(1, 2)).real
        noise = np.exp(log_noise) * self.wp
        ll = -self.weight * (np.sum(logdet + quad)
                             + self.n_rest * np.sum(np.log(noise)) + np.sum(self.rest_diag / noise))
        if not grad:
            return ll
        nb, nc = S.shape[0], S.shape[1]
        G = (Sinv - Sinv @ self.P @ Sinv).reshape(nb, -1)  # d(logdet + tr(S^-1 P)) / dS
        o1, o2, o3 = outer
        g1 = (G @ o1.conj().T).real
        g2 = (G @ o2.conj().T).real
        gx = G @ o3.conj().T.conj()
        p, s2 = np.exp(log_p), np.exp(log_s2)
        dp = -self.weight * p * np.sum(g1 * ker.ringdown + g2 * ker.ringdown_image, axis=0)
        ds2 = -self.weight * s2 * np.sum(g1 * ker.driven + g2 * ker.driven_image
                                         + 2.0 * np.real(ker.cross * m.kappa * gx), axis=0)
        diagG = G[:, ::nc + 1].real.sum(axis=0)
        dn = -self.weight * noise * (diagG + self.n_rest / noise - self.rest_diag / noise ** 2)
        if phase is None:
            return ll, np.concatenate([dp, ds2, dn])
        r, dr_du, dr_dv = _coherent(p, phase)
        h = np.sum(ker.ringdown_cross * gx, axis=0)  # d/dr of the sum: tr(G (r w c c^T + h.c.)) -> 2 Re(w gx) dr
        dre, dim = -self.weight * 2.0 * h.real, self.weight * 2.0 * h.imag
        dp = dp + dre * r.real + dim * r.imag
        du = dre * dr_du.real + dim * dr_du.imag
        dv = dre * dr_dv.real + dim * dr_dv.imag
        return ll, np.concatenate([dp, ds2, dn, du, dv])

    def initial(self, m: Modal, ker):
        """Starting nuisance: noise from the quiet bins, each mode's power from its tallest bin."""
        noise = self.floor / self.wp
        r1 = ker.ringdown
        excess = np.clip(self.trace - np.sum(noise) * self.wp, 0.0, None)
        p = np.max(excess[:, None] / np.maximum(r1, 1e-300) * (r1 > 0.1 * r1.max(axis=0)), axis=0)
        p = np.maximum(p, np.exp(LOG_FLOOR))
        s2 = p * 1e-6
        return np.log(p), np.log(s2), np.log(noise)

    def fit_nuisance(self, m: Modal, start=None, tol: float = 1e-10, noise=None) -> NuisanceFit:
        """Maximise the likelihood over the nuisance parameters (L-BFGS-B in their logs); with
        ``noise`` (log sensor noise) given, over the modes' parameters only. ``start``: a
        :class:`NuisanceFit` (of this or a similar model) or None."""
        ker = self.kernels(m)
        nm = len(m.poles)
        ip, _, inoise = self.initial(m, ker)
        if start is None:  # cold: the modes against the quiet-bin noise first, then everything
            x = NuisanceFit(0.0, ip, ip - 14.0, inoise if noise is None else np.asarray(noise),
                            np.zeros((2, nm)))
            if noise is None:
                x = self._fit(m, ker, x, tol, fixed_noise=True)
        else:
            x = NuisanceFit(0.0, start.log_p, start.log_s2,
                            start.log_noise if noise is None else np.asarray(noise), start.phase)
        try:
            fit = self._fit(m, ker, x, tol, fixed_noise=noise is not None)
            if start is not None and np.any(start.log_p < ip - 3.0):
                # a mode whose power sat at the floor in the start has no gradient to leave it
                # (d/dlog p ~ p): try again with no mode far below its own estimate, keep the better
                x = NuisanceFit(0.0, np.maximum(start.log_p, ip - 3.0), np.maximum(start.log_s2, ip - 17.0),
                                x.log_noise, start.phase)
                other = self._fit(m, ker, x, tol, fixed_noise=noise is not None)
                fit = other if other.loglike > fit.loglike else fit
            return fit
        except np.linalg.LinAlgError:
            if start is None:
                raise
            return self.fit_nuisance(m, None, tol, noise)  # the warm start did not suit this model

    def _fit(self, m, ker, x0: "NuisanceFit", tol, fixed_noise):
        nm = len(m.poles)
        nc = len(x0.log_noise)
        outer = self._outer(m)
        noise = x0.log_noise

        def unpack(x):
            lp, ls = x[:nm], x[nm:2 * nm]
            ln = noise if fixed_noise else x[2 * nm:2 * nm + nc]
            ph = x[-2 * nm:].reshape(2, nm)
            return lp, ls, ln, ph

        parts = [x0.log_p, x0.log_s2] + ([] if fixed_noise else [x0.log_noise]) + [x0.phase.ravel()]
        v0 = np.concatenate(parts)
        v0[:2 * nm] = np.clip(v0[:2 * nm], LOG_FLOOR, 60.0)
        ref = abs(self.loglike(m, ker, *unpack(v0)[:3], outer=outer, phase=unpack(v0)[3])) + 1.0

        def f(x):
            lp, ls, ln, ph = unpack(x)
            try:
                ll, g = self.loglike(m, ker, lp, ls, ln, grad=True, outer=outer, phase=ph)
            except np.linalg.LinAlgError:  # a trial step so extreme that S lost definiteness by round-off
                return 1e30, np.zeros_like(x)
            if fixed_noise:
                g = np.r_[g[:2 * nm], g[2 * nm + nc:]]
            return -ll / ref, -g / ref

        # no mode may carry more than 100 times the record's largest bin: beyond that S spans more than
        # double precision against the sensor noise and round-off, not data, would drive the fit
        big = np.log(100.0 * np.max(self.trace))
        top_p = big - np.log(np.maximum(ker.ringdown.max(axis=0), 1e-300))
        top_s = big - np.log(np.maximum(ker.driven.max(axis=0), 1e-300))
        v0[:nm] = np.minimum(v0[:nm], top_p)
        v0[nm:2 * nm] = np.minimum(v0[nm:2 * nm], top_s)
        bounds = ([(LOG_FLOOR, t) for t in top_p] + [(LOG_FLOOR, t) for t in top_s]
                  + ([] if fixed_noise else [(-80.0, 80.0)] * nc) + [(-50.0, 50.0)] * (2 * nm))
        res = minimize(f, v0, jac=True, method="L-BFGS-B", bounds=bounds,
                       options=dict(maxiter=1000, ftol=tol, gtol=1e-9))
        lp, ls, ln, ph = unpack(res.x)
        return NuisanceFit(-res.fun * ref, lp, ls, np.asarray(ln), ph)


def _coherent(p, phase):
    """r = p (u + i v) / sqrt(1 + u^2 + v^2) (|r| < p) and its derivatives in u and v."""
    u, v = phase
    s = np.sqrt(1.0 + u * u + v * v)
    r = p * (u + 1j * v) / s
    du = p * ((1.0 + v * v) - 1j * u * v) / s ** 3
    dv = p * (-u * v + 1j * (1.0 + u * u)) / s ** 3
    return r, du, dv


def expected_deviance(nu: float, nc: int) -> float:
    """E[2 nu (tr(S^-1 P) - log det(S^-1 P) - nc)] for a Welch matrix of a correct model
    (complex Wishart with nu degrees of freedom): 2 nu (nc log nu - sum_i psi(nu - i))."""
    return 2.0 * nu * (nc * np.log(nu) - sum(digamma(nu - i) for i in range(nc)))


def deviance(S, P, nu: float):
    """Per-bin deviance 2 nu (tr(S^-1 P) - log det(S^-1 P) - nc) of Welch matrices P against S."""
    nc = S.shape[-1]
    X = np.linalg.solve(S, P)
    tr = np.einsum("bii->b", X).real
    sign, logdet = np.linalg.slogdet(X)
    return 2.0 * nu * (tr - logdet.real - nc)


def noise_floor(spectra: Spectra, quantile: float = 0.1) -> np.ndarray:
    """Per-channel white-noise level [scaled units^2 per bin of E|X|^2] from the quietest bins: the
    ``quantile`` of the auto-spectra divided by that quantile of their Gamma(nu, 1/nu) scatter
    (assumes that at least that share of the band is sensor noise)."""
    from scipy.stats import gamma
    diag = np.einsum("bii->bi", spectra.P).real
    return np.quantile(diag, quantile, axis=0) / gamma.ppf(quantile, spectra.nu, scale=1.0 / spectra.nu)


def active_bins(spectra: Spectra, mode_freqs_hz=(), halo: int = 40, false_alarm: float = 1e-3) -> np.ndarray:
    """Bins where lines matter: where any channel rises above its noise floor by more than its
    scatter allows (false-alarm probability ``false_alarm`` per bin), widened by 8 bins, and within
    ``halo`` bins of each frequency in ``mode_freqs_hz``."""
    from scipy.ndimage import binary_dilation
    from scipy.stats import gamma
    diag = np.einsum("bii->bi", spectra.P).real
    thr = gamma.isf(false_alarm, spectra.nu, scale=1.0 / spectra.nu)
    act = np.any(diag > thr * noise_floor(spectra), axis=1)
    act = binary_dilation(act, iterations=8)
    for f in mode_freqs_hz:
        b = int(round(f / spectra.df)) - spectra.first_bin
        act[max(b - halo, 0):max(b + halo + 1, 0)] = True
    return act
