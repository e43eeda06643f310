"""The exact Gaussian likelihood of a record under the linear model (Kalman filter).

The record is the discrete-time state-space model sampled at ``fs``::

    x_{k+1} = A_d x_k + w_k,    y_k = C x_k + D beta + v_k,

with ``A_d = expm(A T)`` of the assembled model (every effect, both conventions, single and double
pendulum), ``w_k`` the exact effect over one sample of white forces and torques on the six physical
inputs (through B, so modes that share a force are correlated), and ``v_k`` white sensor noise per
channel. The state may carry readout-noise states as well:

* ``offset``: a constant per channel (diffuse: its value is unknown), a term of the readout;
* ``drift``: a random walk per channel, in place of the constant (its start is the offset);
* ``red``: Ornstein-Uhlenbeck readout noise per channel at a few corner frequencies (a sum of them
  makes a 1/f-like spectrum), started in its stationary distribution.

The pendulum's own initial state (a ringing start) and the offsets are unknown: beta, d fixed
components in the physical coordinates ``x = (q, q')`` [rad, m, rad/s, m/s] (and the channels'
units for the offsets and drifts), the same for every model of a record. The log-likelihood is the
record's density maximised over beta (the profile likelihood: a likelihood ratio between two models
is then the ordinary one)::

    log L = -1/2 [ M log 2 pi + sum_k log det F_k + sum_k v_k' F_k^-1 v_k - s' S^-1 s ],

M the number of finite samples, ``S = sum E_k' F_k^-1 E_k`` and ``s = sum E_k' F_k^-1 v_k`` with
``E_k = C A_k + D`` the innovations' response to beta (the start ``x_0 = X0 beta`` and the offsets
``D beta``), v_k and F_k the innovations and their covariances of the filter that knows beta. The
quadratic part comes from de Jong's diffuse filter (de Jong 1991, "The diffuse Kalman filter", Ann.
Statist. 19, 1073), which also gives the diffuse likelihood, the density integrated over beta with
a flat prior, ``log L + 1/2 d log 2 pi - 1/2 log det S`` (:attr:`LogLik.diffuse`). Decisions do not
use that one: its -1/2 log det S rises when a damped mode forgets its start, without any better fit
of the data. The log-determinants sum log det F_k do not depend on the data, only on which samples
are present (:func:`known_start_logdet`). A NaN sample (a gap, or a channel missing at that time)
is skipped: no update, the prediction goes on.

Two implementations: :func:`loglike_reference`, plain numpy, the augmented filter throughout (the
tests' reference, checked against the dense Gaussian density of short records), and the C loop
(``native/kalman.c``, :func:`loglike`), which collapses the diffuse part once the start is
determined and switches to the steady-state gain once the covariance has converged to the
solution of the Riccati equation (found by doubling, :func:`riccati`).
"""
from __future__ import annotations

import math
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .model import OUTPUTS
from .parameters import ParameterError
from .statespace import _phi1, zoh


@dataclass(frozen=True)
class Noise:
    """The noise model of a record.

    Attributes
    ----------
    force_asd : tuple of 6 float
        One-sided amplitude spectral density of white forces [N/sqrt(Hz)] on ``F_x, F_y, F_z`` and
        torques [N m/sqrt(Hz)] on ``tau_x, tau_y, tau_z`` (:data:`peterfmu.model.INPUTS`).
    sensor_asd : tuple of 6 float
        White readout noise per channel of :data:`peterfmu.model.OUTPUTS` [m/sqrt(Hz), rad/sqrt(Hz)];
        a standard deviation ``asd sqrt(fs / 2)`` per sample.
    offset : bool
        A constant of unknown value in every channel (diffuse).
    drift_asd : tuple of 6 float
        Random-walk drift per channel: the one-sided ASD of its rate [unit/s/sqrt(Hz)]; 0: none.
        A channel with a drift has no separate offset (the walk's start is it).
    red_hz : tuple of float
        Corner frequencies [Hz] of the Ornstein-Uhlenbeck readout-noise states.
    red_asd : tuple of tuples
        Per corner, per channel, the one-sided ASD below the corner [unit/sqrt(Hz)]:
        PSD(f) = red_asd^2 / (1 + (f / red_hz)^2).
    """

    force_asd: tuple = (3e-10, 3e-10, 3e-9, 1e-13, 1e-13, 1e-13)
    sensor_asd: tuple = (1e-9, 1e-9, 1e-9, 1e-8, 1e-8, 1e-8)
    offset: bool = True
    drift_asd: tuple = (0.0,) * 6
    red_hz: tuple = ()
    red_asd: tuple = ()


@dataclass
class Discrete:
    """The sampled model the filter runs on.

    Attributes
    ----------
    A : ndarray (n, n)
        Transition over one sample.
    Q : ndarray (n, n)
        Covariance of the state increment over one sample.
    C : ndarray (p, n)
        Readout of the record's channels.
    R : ndarray (p,)
        Variance of each channel's white noise per sample.
    X0 : ndarray (n, d)
        The state's response to the diffuse vector beta at the start: the first ``d1`` columns are
        columns of the identity (the physical states, the drifts), the others zero.
    D : ndarray (p, d)
        The readout's response to beta: zero in the first ``d1`` columns, one column per channel
        offset after them.
    d1 : int
        How many of beta's components are the state's start (the rest: offsets).
    P0 : ndarray (n, n)
        Covariance of the start's non-diffuse part (the red-noise states' stationary one).
    channels : tuple of str
    states : tuple of str
        Names of the state's components.
    """

    A: np.ndarray
    Q: np.ndarray
    C: np.ndarray
    R: np.ndarray
    X0: np.ndarray
    D: np.ndarray
    d1: int
    P0: np.ndarray
    channels: tuple
    states: tuple = field(default_factory=tuple)
    n_physical: int = 0


def _eig(A):
    """Eigen-decomposition of A and whether its eigenbasis is well conditioned enough to use."""
    lam, V = np.linalg.eig(A)
    return lam, V, np.linalg.cond(V) < 1e8


def transition(A, T, eig=None):
    """e^{A T}: V diag(e^{lam T}) V^-1 in the eigenbasis where it is well conditioned (as Q_d), the
    balanced Pade exponential (:func:`peterfmu.statespace.zoh`) otherwise."""
    lam, V, ok = eig or _eig(A)
    if not ok:
        return zoh(A, np.zeros((A.shape[0], 1)), T)[0]
    return np.linalg.solve(V.T, (V * np.exp(lam * T)).T).T.real


def process_noise(A, G, W, T, eig=None):
    """Covariance of the state increment over ``T`` [s] driven by white noise of two-sided PSD ``W``
    entering by ``G``: Q_d = int_0^T e^{A s} G W G' e^{A' s} ds, in closed form in the eigenbasis of A
    (A = V diag(lam) V^-1): Q_d = V [M_ij T phi1((lam_i + conj lam_j) T)] V^H, M = V^-1 G W G' V^-H.
    No exponential of a large augmented matrix: near a slow, undamped mode that loses digits.
    Falls back to Van Loan's exponential where A has no well-conditioned eigenbasis."""
    lam, V, ok = eig or _eig(A)
    if not ok:
        from .synth import process_noise as van_loan
        return van_loan(A, G, W, T)
    Gt = np.linalg.solve(V, G)
    M = Gt @ W @ Gt.conj().T
    Qm = M * (T * _phi1((lam[:, None] + lam[None, :].conj()) * T))
    Q = (V @ Qm @ V.conj().T).real
    return 0.5 * (Q + Q.T)


UNOBSERVABLE_RTOL = 1e-10
"""A mode whose readout |C v| is below this share of |C| |v| is unobservable in the record's channels."""


def observable_basis(C, eig):
    """Orthonormal basis T (n, r) of the complement of the unobservable subspace of (A, C), or None
    where every mode is observable (or A has no well-conditioned eigenbasis).

    The unobservable subspace N is spanned by the modes that no channel sees (C v = 0: the bounce
    in a record without z); it is invariant under A, so T' A N = 0 and z = T' x evolves on its own:
    z' = T' A T z + T' w, y = C T z. The likelihood of the record is that of the reduced model
    exactly, and its filter stays finite where the full one's covariance of N grows without bound.
    """
    lam, V, ok = eig
    if not ok:
        return None
    seen = np.linalg.norm(C @ V, axis=0) / (np.linalg.norm(C) * np.linalg.norm(V, axis=0))
    hidden = seen < UNOBSERVABLE_RTOL
    if not hidden.any():
        return None
    Vh = V[:, hidden]
    N, sv, _ = np.linalg.svd(np.hstack([Vh.real, Vh.imag]), full_matrices=False)
    N = N[:, sv > 1e-12 * sv[0]]
    U = np.linalg.svd(N, full_matrices=True)[0]
    return U[:, N.shape[1]:]


def discretize(lin, noise: Noise, fs: float, channels=OUTPUTS) -> Discrete:
    """The sampled model of ``lin`` (:class:`peterfmu.model.LinearModel`) under ``noise``, for a record
    of ``channels`` at ``fs`` [Hz]."""
    from scipy.linalg import block_diag
    T = 1.0 / fs
    A, B, Cs, _ = lin.state_space()
    nx = A.shape[0]
    idx = [OUTPUTS.index(c) for c in channels]
    p = len(idx)
    eig = _eig(A)
    Ad = transition(A, T, eig)
    W = np.diag(np.asarray(noise.force_asd, float) ** 2 / 2.0)  # two-sided PSD of the forces
    Qp = process_noise(A, B, W, T, eig)
    Cp = Cs[idx]
    names = [f"{c}" for c in lin.coordinates] + [f"{c}_dot" for c in lin.coordinates]
    Tb = observable_basis(Cp, eig)
    if Tb is not None:  # the modes no channel sees left out (exactly: see observable_basis)
        Ad, Qp, Cp = Tb.T @ Ad @ Tb, Tb.T @ Qp @ Tb, Cp @ Tb
        nx = Tb.shape[1]
        names = [f"observable_{k}" for k in range(nx)]
    blocks_A, blocks_Q, cols_C, start, p0 = [Ad], [Qp], [Cp], [True] * nx, [0.0] * nx
    offsets = []
    drift = np.asarray(noise.drift_asd, float)[idx]
    for j, c in enumerate(channels):
        if drift[j] > 0:  # random walk: increment variance a^2 T / 2 (two-sided PSD a^2 / 2 of its rate)
            blocks_A.append(np.ones((1, 1)))
            blocks_Q.append(np.full((1, 1), drift[j] ** 2 * T / 2.0))
            cols_C.append(np.eye(p)[:, [j]])
            start.append(True)
            p0.append(0.0)
            names.append(f"drift_{c}")
        elif noise.offset:
            offsets.append(j)
    for fc, asds in zip(noise.red_hz, noise.red_asd):
        wc = 2.0 * math.pi * fc
        a = math.exp(-wc * T)
        for j, c in enumerate(channels):
            level = float(np.asarray(asds, float)[idx][j])
            if level <= 0:
                continue
            stat = level ** 2 * wc / 4.0  # q / (2 wc) with q = level^2 wc^2 / 2, the drive's two-sided PSD
            blocks_A.append(np.full((1, 1), a))
            blocks_Q.append(np.full((1, 1), stat * (1.0 - a * a)))
            cols_C.append(np.eye(p)[:, [j]])
            start.append(False)
            p0.append(stat)
            names.append(f"red_{c}_{fc:g}Hz")
    Afull = block_diag(*blocks_A)
    n = Afull.shape[0]
    d1 = int(np.sum(start))
    X0 = np.zeros((n, d1 + len(offsets)))
    X0[np.flatnonzero(start), np.arange(d1)] = 1.0
    D = np.zeros((p, d1 + len(offsets)))
    D[offsets, d1 + np.arange(len(offsets))] = 1.0
    R = np.asarray(noise.sensor_asd, float)[idx] ** 2 * fs / 2.0
    return Discrete(Afull, block_diag(*blocks_Q), np.hstack(cols_C), R, X0, D, d1, np.diag(p0), tuple(channels),
                    tuple(names), nx)


@dataclass
class LogLik:
    """The log-likelihood of a record and what it is made of.

    Attributes
    ----------
    value : float
        log L maximised over the start and the offsets (beta): the profile likelihood
        -1/2 [M log 2 pi + logdet + quadratic] (see the module docstring).
    n_obs : int
        Finite samples M (all channels counted).
    n_diffuse : int
        Dimension d of beta.
    quadratic : float
        sum v' F^-1 v - s' S^-1 s: the innovations' quadratic sum with beta at its estimate (the
        part a common noise scale multiplies by its inverse).
    logdet : float
        sum_k log det F_k of the filter that knows beta (:func:`known_start_logdet`).
    innovations : ndarray (N, p) or None
        Each channel's innovation over its own standard deviation, v_kc / sqrt(F_k,cc) (white with
        unit variance under the model), NaN where a sample is missing and while the start is not yet
        determined (the C loop: until it is folded in; the reference: while S is singular, after
        which it gives the innovation with beta at its estimate from the samples before).
    terms : ndarray (N,) or None
        Each sample's -1/2 (log det F_k + v_k' F_k^-1 v_k) (no diffuse part, no 2 pi; NaN where the
        innovations are).
    """

    value: float
    n_obs: int
    n_diffuse: int
    quadratic: float
    logdet: float
    innovations: np.ndarray | None = None
    terms: np.ndarray | None = None
    fold_at: int = -1
    """Sample after which the start was folded into the state (-1: the reference, which never does)."""
    steady_at: int = -1
    """Sample from which the steady-state gain ran (-1: never)."""
    offsets: np.ndarray | None = None
    """The offsets' posterior mean [channel units] (the components of beta after ``d1``)."""
    offset_memory: int = -1
    """Samples after which the steady filter has forgotten a stretch's start (its closed loop's
    largest entry below 1e-20): the offsets' sums keep only those (-1: not reached)."""
    diffuse: float = math.nan
    """de Jong's diffuse log-likelihood, the density integrated over beta with a flat prior:
    ``value - 1/2 log det S + 1/2 d log 2 pi``."""

    def scaled(self, c: float) -> float:
        """log L with every noise covariance (Q, R, P0) multiplied by ``c``: the filter's gains are
        unchanged, so log L(c) = -1/2 [M (log 2 pi + log c) + logdet + quadratic / c]."""
        m = self.n_obs
        return -0.5 * (m * (math.log(2 * math.pi) + math.log(c)) + self.logdet + self.quadratic / c)

    def best_scale(self) -> float:
        """The common noise scale c that maximises :meth:`scaled`: quadratic / M."""
        return self.quadratic / self.n_obs


def _finish(n_obs, d, logdet_f, quad, s, S, innovations=None, terms=None, d1=0) -> LogLik:
    """log L from the filter's sums (the diffuse part's s' S^-1 s and log det S with an equilibrated
    Cholesky factor: S's entries span the physical units' squares)."""
    if d:
        sc = np.sqrt(np.diag(S))
        if not np.all(sc > 0):
            raise np.linalg.LinAlgError("the record does not determine the start: some direction of the "
                                        "initial state is never seen")
        Ss = S / np.outer(sc, sc)
        L = np.linalg.cholesky(Ss)
        u = np.linalg.solve(L, s / sc)
        quad = quad - float(u @ u)
        logdet_s = 2.0 * float(np.sum(np.log(np.diag(L)))) + 2.0 * float(np.sum(np.log(sc)))
        beta = np.linalg.solve(L.T, u) / sc
    else:
        logdet_s = 0.0
        beta = np.zeros(0)
    value = -0.5 * (n_obs * math.log(2 * math.pi) + logdet_f + quad)
    diffuse = -0.5 * ((n_obs - d) * math.log(2 * math.pi) + logdet_f + logdet_s + quad)
    return LogLik(value, n_obs, d, quad, logdet_f, innovations, terms, offsets=beta[d1:], diffuse=diffuse)


@dataclass(frozen=True)
class Runs:
    """A record's runs of consecutive samples with the same channels present (:func:`runs`).

    Attributes
    ----------
    masks : ndarray (u, p) of bool
        The distinct sets of channels present.
    which : ndarray (r,) of int
        Each run's set (a row of ``masks``).
    length : ndarray (r,) of int
        Each run's number of samples.
    """

    masks: np.ndarray
    which: np.ndarray
    length: np.ndarray
    means: np.ndarray | None = None
    """Each channel's mean over its finite samples, as the C loop sums it (None without the loop)."""


def runs(y) -> Runs:
    """The :class:`Runs` of ``y`` (N, p; NaN: missing)."""
    from . import fastlik
    y = np.ascontiguousarray(y, float)
    obs = np.isfinite(y)
    N = len(obs)
    if N == 0:
        return Runs(np.zeros((0, obs.shape[1]), bool), np.zeros(0, int), np.zeros(0, int))
    first = np.concatenate([[0], np.flatnonzero(np.any(obs[1:] != obs[:-1], axis=1)) + 1])
    length = np.diff(np.concatenate([first, [N]]))
    masks, which = np.unique(obs[first], axis=0, return_inverse=True)
    means, f = None, fastlik.means()
    if f is not None:
        means = np.zeros(y.shape[1])
        f(N, y.shape[1], y.ctypes.data, means.ctypes.data)
    return Runs(masks, np.asarray(which).reshape(-1), length, means)


def _root(G):
    """A factor Lg (n, r) with Lg Lg' = G (symmetric positive semi-definite; its null space left out)."""
    w, V = np.linalg.eigh(0.5 * (G + G.T))
    keep = w > 0
    return V[:, keep] * np.sqrt(w[keep])


def _chol_logdet(M):
    """(log det M, lower Cholesky factor) of a symmetric positive definite M."""
    L = np.linalg.cholesky(0.5 * (M + M.T))
    return 2.0 * float(np.sum(np.log(np.diag(L)))), L


def _compose(first, then):
    """The Riccati map of ``first`` followed by ``then``.

    A map ``(A, G, H, c)`` takes the predicted covariance P over a run of samples to
    ``A P (I + G P)^-1 A' + H`` and adds ``c + log det(I + G P)`` to sum_k log det F_k (one sample:
    the record's A, G = C' R^-1 C of the channels present, H = Q, c = log det R). The composition
    is the structured doubling algorithm's (Chu, Fan & Lin 2005), with every determinant that of a
    symmetric positive definite I + Lg' H Lg."""
    A1, G1, H1, c1 = first
    A2, G2, H2, c2 = then
    L2 = _root(G2)
    if L2.shape[1] == 0:  # no channel present: prediction only
        return A2 @ A1, G1, H2 + A2 @ H1 @ A2.T, c1 + c2
    ld, Lm = _chol_logdet(np.eye(L2.shape[1]) + L2.T @ H1 @ L2)
    X = np.linalg.solve(Lm, L2.T)                       # Lm^-1 L2'
    inner = np.eye(len(A1)) - H1 @ L2 @ np.linalg.solve(Lm.T, X)  # (I + H1 G2)^-1
    Y, Z = X @ A1, X @ H1
    G = G1 + Y.T @ Y                                   # G1 + A1' G2 (I + H1 G2)^-1 A1
    H = H2 + A2 @ (H1 - Z.T @ Z) @ A2.T                # H2 + A2 H1 (I + G2 H1)^-1 A2'
    return A2 @ inner @ A1, 0.5 * (G + G.T), 0.5 * (H + H.T), c1 + c2 + ld


def _apply(T, P):
    """(the map's addition to sum log det F_k, the covariance after it) from P."""
    A, G, H, c = T
    L = _root(G)
    if L.shape[1] == 0:
        return c, A @ P @ A.T + H
    ld, Lm = _chol_logdet(np.eye(L.shape[1]) + L.T @ P @ L)
    Z = np.linalg.solve(Lm, L.T @ P)
    Pn = A @ (P - Z.T @ Z) @ A.T + H
    return c + ld, 0.5 * (Pn + Pn.T)


def known_start_logdet(sys: Discrete, record_runs: Runs, native: bool = True) -> float:
    """sum_k log det F_k of the Kalman filter that knows beta (the start and the offsets): its
    covariance starts at P0 and does not depend on the data, only on which samples are present.

    Each run of samples with the same channels is one Riccati map, the run's length in binary
    powers of the one-sample map (doubling), so the cost is ~log2 N small-matrix products per
    run, not a covariance recursion over the record: in C (``pf_known_logdet``), or in numpy
    where the library is not available (and with ``native=False``)."""
    if native:
        from . import fastlik
        f = fastlik.known_logdet()
        if f is not None:
            arrs = [np.ascontiguousarray(a, float) for a in (sys.A, sys.Q, sys.C, sys.R, sys.P0)]
            masks = np.ascontiguousarray(record_runs.masks, np.uint8)
            which = np.ascontiguousarray(record_runs.which, np.int_)
            length = np.ascontiguousarray(record_runs.length, np.int_)
            out = np.zeros(1)
            status = f(sys.A.shape[0], sys.C.shape[0], *(a.ctypes.data for a in arrs), len(masks),
                       masks.ctypes.data, len(length), which.ctypes.data, length.ctypes.data, out.ctypes.data)
            if status:
                raise np.linalg.LinAlgError("the known start's covariance lost its positive definiteness "
                                            f"(status {status}: round-off only)")
            return float(out[0])
    n = sys.A.shape[0]
    R = np.asarray(sys.R, float)
    powers = {}
    P = np.asarray(sys.P0, float).copy()
    total = 0.0
    for u, j in zip(record_runs.which, record_runs.length):
        u, j = int(u), int(j)
        if u not in powers:
            obs = record_runs.masks[u]
            Co, Ro = sys.C[obs], R[obs]
            one = (sys.A, Co.T @ (Co / Ro[:, None]) if obs.any() else np.zeros((n, n)), sys.Q,
                   float(np.sum(np.log(Ro))))
            powers[u] = [one]
        pw, i = powers[u], 0
        while j:
            if i == len(pw):
                pw.append(_compose(pw[-1], pw[-1]))
            if j & 1:
                add, P = _apply(pw[i], P)
                total += add
            j >>= 1
            i += 1
    return total


def loglike_reference(y, sys: Discrete, keep: bool = False) -> LogLik:
    """log L of ``y`` (N, p; NaN: missing) by the augmented (diffuse) Kalman filter throughout, in plain
    numpy (de Jong 1991): the reference of the tests and of :func:`loglike`.

    Parameters
    ----------
    y : ndarray (N, p)
        The record in the channels of ``sys`` [m, rad].
    sys : Discrete
    keep : bool
        Also return the standardized innovations and per-sample terms.
    """
    y = np.asarray(y, float)
    N, p = y.shape
    A, Q, C = sys.A, sys.Q, sys.C
    n, d = sys.X0.shape
    a = np.zeros(n)
    Am = sys.X0.astype(float).copy()
    P = sys.P0.astype(float).copy()
    S = np.zeros((d, d))
    s = np.zeros(d)
    quad = logdet = 0.0
    n_obs = 0
    innov = np.full((N, p), np.nan) if keep else None
    terms = np.zeros(N) if keep else None
    for k in range(N):
        obs = np.isfinite(y[k])
        if obs.any():
            Ck = C[obs]
            v = y[k, obs] - Ck @ a
            E = Ck @ Am + sys.D[obs]
            F = Ck @ P @ Ck.T + np.diag(sys.R[obs])
            L = np.linalg.cholesky(F)
            lv = np.linalg.solve(L, v)
            lE = np.linalg.solve(L, E)
            ld = 2.0 * float(np.sum(np.log(np.diag(L))))
            logdet += ld
            quad += float(lv @ lv)
            n_obs += int(obs.sum())
            if keep and d == 0:
                innov[k, obs] = v / np.sqrt(np.diag(F))
                terms[k] = -0.5 * (ld + float(lv @ lv))
            elif keep:  # the proper innovation: with beta at its estimate from the samples before
                sc = np.sqrt(np.diag(S))
                if np.all(sc > 0) and np.linalg.cond(S / np.outer(sc, sc)) < 1e8:
                    Si = np.linalg.inv(S / np.outer(sc, sc)) / np.outer(sc, sc)
                    ve = v - E @ (Si @ s)
                    Fe = F + E @ Si @ E.T
                    innov[k, obs] = ve / np.sqrt(np.diag(Fe))
                    le = np.linalg.solve(np.linalg.cholesky(Fe), ve)
                    terms[k] = -0.5 * (2.0 * float(np.sum(np.log(np.diag(np.linalg.cholesky(Fe))))) + float(le @ le))
                else:
                    terms[k] = np.nan
            s += lE.T @ lv
            S += lE.T @ lE
            Kf = np.linalg.solve(L.T, np.linalg.solve(L, Ck @ P)).T  # P C' F^-1
            a = a + Kf @ v
            Am = Am - Kf @ E
            P = P - Kf @ Ck @ P
        a = A @ a
        Am = A @ Am
        P = A @ P @ A.T + Q
        P = 0.5 * (P + P.T)
    return _finish(n_obs, d, logdet, quad, s, S, innov, terms, sys.d1)


def riccati(A, Q, C, R, tol: float = 1e-14, max_iter: int = 200):
    """The predicted-state covariance P of the steady-state Kalman filter, the stabilizing solution of
    P = A P A' - A P C' (C P C' + R)^-1 C P A' + Q, by the structured doubling algorithm (Chu, Fan
    & Lin 2005, SDA-1 on the dual control problem): k iterations are 2^k steps of the Riccati
    recursion, so a pole 1e-6 inside the unit circle (a slow, undamped torsion at 25 Hz) costs ~25
    iterations; scipy's ``solve_discrete_are`` refuses such poles.

    Parameters
    ----------
    A, Q : ndarray (n, n)
    C : ndarray (p, n)
    R : ndarray (p,) or (p, p)
    """
    R = np.diag(R) if np.ndim(R) == 1 else np.asarray(R)
    n = A.shape[0]
    Ak = A.T.copy()
    Gk = C.T @ np.linalg.solve(R, C)
    Hk = Q.copy()
    eye = np.eye(n)
    for _ in range(max_iter):
        W = eye + Gk @ Hk
        WiA = np.linalg.solve(W, Ak)        # W^-1 A_k
        WiG = np.linalg.solve(W, Gk)        # W^-1 G_k
        H_new = Hk + Ak.T @ Hk @ WiA        # H + A' H W^-1 A  (H W^-1 = ... symmetric form below)
        G_new = Gk + Ak @ WiG @ Ak.T
        Ak = Ak @ WiA
        H_new = 0.5 * (H_new + H_new.T)
        G_new = 0.5 * (G_new + G_new.T)
        change = np.max(np.abs(H_new - Hk)) / max(np.max(np.abs(H_new)), 1e-300)
        Hk, Gk = H_new, G_new
        if change < tol:
            break
    return Hk


STEADY_TOL = 1e-6
"""With the per-sample records (``keep=True``) the filter takes the steady-state gain once what is
left of the record times sum_c |C (P - Pinf) C'|_cc / Finf_cc, a bound on what the switch changes in
log L [units], is below this (tested against the reference, which never switches). Without them the
switch is exact at any sample (the covariance's excess over Pinf is integrated out as a Gaussian
regression: ``native/kalman.c``) and is taken early."""
FOLD_PIVOT = 1e-4
"""The start is folded into the state once the smallest pivot of its equilibrated Cholesky factor
exceeds this (a condition number below ~1e8)."""


def constant_channels(sys: Discrete) -> np.ndarray:
    """Which channels (p,) carry a constant that is one of beta's components: an offset (a column of
    D) or a diffuse state that stays constant and is read by that channel alone (a drift's start).
    log L is invariant to adding any constant to them."""
    p = sys.C.shape[0]
    out = np.zeros(p, bool)
    for col in range(sys.d1, sys.D.shape[1]):
        out |= sys.D[:, col] == 1.0
    n = sys.A.shape[0]
    for col in range(sys.d1):
        i = int(np.argmax(np.abs(sys.X0[:, col])))
        unit = np.zeros(n)
        unit[i] = 1.0
        if not (np.array_equal(sys.X0[:, col], unit) and np.array_equal(sys.A[i], unit)
                and np.array_equal(sys.A[:, i], unit)):
            continue
        seen = np.flatnonzero(sys.C[:, i])
        if len(seen) == 1 and sys.C[seen[0], i] == 1.0:
            out[seen[0]] = True
    return out


def loglike(y, sys: Discrete, keep: bool = False, steady: bool = True, record_runs: Runs | None = None) -> LogLik:
    """log L of ``y`` (N, p; NaN: missing) under ``sys``, by the C loop (``native/kalman.c``): the
    augmented filter until the start is determined, then the ordinary one, then the steady-state
    gain of :func:`riccati` with the covariance's excess over it integrated out exactly;
    :func:`loglike_reference` where the library is not available. Channels with an offset or a
    drift are taken about their mean inside (log L does not change; the sums keep their digits).

    Parameters
    ----------
    y : ndarray (N, p)
        The record in the channels of ``sys`` [m, rad].
    sys : Discrete
    keep : bool
        Also return the standardized innovations and per-sample terms (with the offsets at zero:
        see :func:`innovations` for those with the offsets estimated).
    steady : bool
        Use the steady-state gain (False: the covariance recursion throughout).
    record_runs : Runs, optional
        ``runs(y)``, where a caller evaluates the same record many times.
    """
    from . import fastlik
    f = fastlik.kalman()
    if f is None:
        return loglike_reference(y, sys, keep)
    y = np.ascontiguousarray(y, float)
    N, p = y.shape
    n, d = sys.X0.shape
    pinf = np.ascontiguousarray(riccati(sys.A, sys.Q, sys.C, sys.R), float) if steady else None
    innov = np.empty((N, p)) if keep else None
    terms = np.empty(N) if keep else None
    lvbuf = _scratch(N, p) if steady else None  # the steady stretches' innovations (the augmented columns' sums)
    rr = record_runs if record_runs is not None else runs(y)
    centred = constant_channels(sys).astype(np.intc)
    status, out, beta, centre = _call(f, y, sys, pinf, lvbuf, centred, innov=innov, terms=terms,
                                      centre=_centre_of(rr, centred))
    _raise_status(status, N, p, d)
    return _loglik(out, sys, beta, centre, known_start_logdet(sys, rr), innov, terms)


def _centre_of(rr: Runs, centred) -> np.ndarray | None:
    """The centre the C loop takes the ``centred`` channels about: the record's means as
    :func:`runs` summed them (the loop's own sums, so it need not sum them again), or None."""
    return None if rr.means is None else np.where(centred != 0, rr.means, 0.0)


_SCRATCH = threading.local()


def _scratch(N: int, p: int) -> np.ndarray:
    """An (N, p) work array for the C loop, kept per thread: a fresh one for every evaluation of a
    long record would have its pages touched for the first time, and zeroed, each time."""
    buf = getattr(_SCRATCH, "lvbuf", None)
    if buf is None or buf.shape != (N, p):
        buf = _SCRATCH.lvbuf = np.empty((N, p))
    return buf


def _call(f, y, sys: Discrete, pinf, lvbuf, centred, innov=None, terms=None, mode=0, sched=None, stats=None,
          astore=None, centre=None):
    """One run of the C loop ``f`` (``pf_kalman``): (status, out, beta, centre); ``centre`` given
    (a frozen run's, mode 2) or computed."""
    N, p = y.shape
    n, d = sys.X0.shape
    arrs = [np.ascontiguousarray(a, float) for a in (sys.A, sys.Q, sys.C, sys.R, sys.X0, sys.D, sys.P0)]
    out = np.zeros(8)
    beta = np.zeros(max(d - sys.d1, 1))
    given = centre is not None
    centre = np.zeros(p) if centre is None else centre.copy()

    def ptr(a):
        return None if a is None else a.ctypes.data

    status = f(N, p, n, d, sys.d1, y.ctypes.data, *(a.ctypes.data for a in arrs), ptr(pinf), STEADY_TOL, FOLD_PIVOT,
               out.ctypes.data, beta.ctypes.data, ptr(innov), ptr(terms), ptr(lvbuf), centred.ctypes.data,
               centre.ctypes.data, mode, ptr(sched), 0 if stats is None else len(stats), ptr(stats), ptr(astore),
               int(given))
    return status, out, beta, centre


def _loglik(out, sys: Discrete, beta, centre, ell, innov=None, terms=None) -> "LogLik":
    """The :class:`LogLik` of a C run's outputs and the known start's sum log det F_k ``ell``."""
    m, d = int(out[2]), sys.X0.shape[1]
    return LogLik(-0.5 * (m * math.log(2 * math.pi) + ell + out[1]), m, d, float(out[1]), ell,
                  innov, terms, int(out[3]), int(out[4]),
                  beta[:d - sys.d1] + sys.D[:, sys.d1:].T @ centre, int(out[5]),
                  diffuse=-0.5 * ((m - d) * math.log(2 * math.pi) + out[0] + out[1]))


def _raise_status(status, N, p, d):
    """The C loop's status as the LinAlgError it stands for (0: nothing)."""
    if status == N + 1:
        raise np.linalg.LinAlgError("the record does not determine the start: some direction of the initial "
                                    "state or an offset is never seen")
    if status > 0:
        raise np.linalg.LinAlgError(f"innovation covariance not positive definite at sample {status - 1}")
    if status == -2:
        raise np.linalg.LinAlgError("the steady-state filter has a unit pole: the offsets cannot be told from a "
                                    "mode of the model")
    if status == -3:
        raise np.linalg.LinAlgError("the steady filter's covariance excess lost its positive definiteness to "
                                    "round-off")
    if status < 0:
        raise np.linalg.LinAlgError(f"the filter cannot run on this model ({p} channels, {d} diffuse "
                                    "components: at most 64 and 256)")


@dataclass
class Gradient:
    """log L and the gradient of its two sums (:func:`gradient`).

    Attributes
    ----------
    value : LogLik
        log L at ``x``.
    logdet, quadratic : ndarray (k,)
        The derivatives of :attr:`LogLik.logdet` and :attr:`LogLik.quadratic` by ``x``.
    """

    value: "LogLik"
    logdet: np.ndarray | None
    quadratic: np.ndarray | None

    def scaled(self, c: float) -> np.ndarray:
        """The gradient of :meth:`LogLik.scaled` at the noise scale ``c`` (the gains do not depend on it)."""
        return -0.5 * (self.logdet + self.quadratic / c)


def _cheaper_than_differences(N, nonsteady, runs, evaluations):
    """Whether :func:`gradient` costs less than ``evaluations`` of log L, counted in steady samples:
    a non-steady sample (covariance recursion, augmented columns) costs about eight, a call about 500 (the Riccati solution, the model's assembly); the gradient is a
    recorded run, the reverse sweep (about two runs) and ``runs`` frozen runs over the non-steady
    samples. (A record with many gaps has many stretches, each with statistics to differentiate by.)"""
    grad = 3 * N + runs * (8 * nonsteady + 500)
    differences = evaluations * (N + 8 * nonsteady + 500)
    return grad < differences


def _steady_matrices(sys: Discrete, pinf):
    """(A, AG, Li, H, Phi) of the steady loop: Li = Linf^-1 (Linf Linf' = C Pinf C' + R),
    H = Li C, AG = A Pinf C' Li', Phi = A - AG H."""
    F = sys.C @ pinf @ sys.C.T + np.diag(sys.R)
    L = np.linalg.cholesky(0.5 * (F + F.T))
    Li = np.linalg.solve(L, np.eye(len(L)))
    H = Li @ sys.C
    AG = sys.A @ pinf @ sys.C.T @ Li.T
    return sys.A, AG, Li, H, sys.A - AG @ H


class _Now:
    """A call made at once, with a future's ``result``."""

    def __init__(self, fn, *a):
        self.value = fn(*a)

    def result(self):
        return self.value


def _submit_once(memo, submit, fn, i, step):
    """``submit(fn, i, step)`` once per (i, step); i = -1 with step 0: the point itself."""
    key = (i, step)
    if key not in memo:
        memo[key] = submit(fn, i, step)
    return memo[key]


def gradient(y, system, x, h, bounds=None, always: bool = False, threads: int = 1,
             against: int | None = None, record_runs: Runs | None = None) -> "Gradient | None":
    """log L at ``x`` and the gradient of its sums by ``x``, exact to the central differences of
    small matrices: about three evaluations of the record whatever the number of parameters.

    The steady stretches (constant gain) carry nearly all samples. Their innovations reach log L
    only through a few statistics per stretch (the sum of their squares, their sum, z of the
    offsets' closed form, the state at the stretch's end: ``native/kalman.c``). So

    * a recorded run keeps the schedule (fold, stretches), the statistics and the steady samples'
      states and innovations;
    * frozen runs (the record's non-steady samples only, the statistics as recorded) give the
      explicit dependence: on ``x`` by central differences of steps ``h`` and on each statistic
      (exactly: the quadratic sum is quadratic in them);
    * one reverse sweep over the steady samples (``pf_adjoint``) turns the statistics' dependence
      on the steady matrices (A, AG, Li, H, Phi) and on each stretch's start into seven sums,
      contracted with those matrices' central differences;
    * the log-determinant sum (:func:`known_start_logdet`) does not depend on the data: its
      central differences directly.

    Parameters
    ----------
    y : ndarray (N, p)
    system : callable
        ``system(x) -> Discrete``.
    x, h : ndarray (k,)
        The point and the difference steps.
    bounds : sequence of (lo, hi), optional
        A coordinate within a step of a bound is differenced one-sided, away from it.
    always : bool
        Also where differencing log L would be cheaper (short records with gaps).
    threads : int
        Threads for the frozen runs (the reverse sweep runs beside them).
    against : int, optional
        The evaluations of log L the alternative costs (default: forward differences, k + 1).
    record_runs : Runs, optional
        :func:`runs` of ``y``, where the caller has it.

    Returns
    -------
    Gradient, or None where it does not apply (no C library, a schedule the frozen runs cannot
    follow, a step where the model is not valid): then difference log L. Where differences are
    cheaper (or there is no steady stretch) the Gradient has only its value (``logdet`` None).
    """
    from . import fastlik
    f, adj = fastlik.kalman(), fastlik.adjoint()
    if f is None or adj is None:
        return None
    y = np.ascontiguousarray(y, float)
    N, p = y.shape
    x = np.asarray(x, float)
    sys0 = system(x)
    n, d = sys0.X0.shape
    maxst = N // 64 + 2
    SW = 1 + 2 * p + 4 * n  # q, sumlv, z, a at the end, a at the start, the last stretch's weights
    centred = constant_channels(sys0).astype(np.intc)

    sched = np.zeros(3 + 2 * maxst, np.int_)
    stats = np.zeros((maxst, SW))
    astore = np.empty((N, n))
    lvbuf = np.empty((N, p))  # (the recorded run's; a frozen run neither reads nor writes it)
    pinf0 = np.ascontiguousarray(riccati(sys0.A, sys0.Q, sys0.C, sys0.R), float)
    rr = record_runs if record_runs is not None else runs(y)
    status, out, beta, centre = _call(f, y, sys0, pinf0, lvbuf, centred, mode=1, sched=sched, stats=stats,
                                      astore=astore, centre=_centre_of(rr, centred))
    if status == -4:
        return None
    _raise_status(status, N, p, d)
    value = _loglik(out, sys0, beta, centre, known_start_logdet(sys0, rr))
    nst = int(sched[2])
    if nst == 0:
        return Gradient(value, None, None)
    spans = sched[3:3 + 2 * nst].reshape(nst, 2)
    steady_samples = int(np.sum(spans[:, 1] - spans[:, 0]))
    k = len(x)
    n_frozen = 2 * k + 2 * nst * (p + 2 * n) - 2 * n - (2 * (p + n) if out[6] == 1 else 0)
    if not always and not _cheaper_than_differences(N, N - steady_samples, n_frozen, against or k + 1):
        return Gradient(value, None, None)

    stats = stats[:nst].copy()
    sched = sched[:3 + 2 * nst].copy()

    def frozen(sys, st, pinf=None):
        st = st.copy()
        if pinf is None:
            pinf = np.ascontiguousarray(riccati(sys.A, sys.Q, sys.C, sys.R), float)
        status, out, _, _ = _call(f, y, sys, pinf, lvbuf, centred, mode=2, sched=sched.copy(), stats=st,
                                  centre=centre)
        if status:
            raise np.linalg.LinAlgError("frozen run failed")
        return out, st[:nst, 1 + p + 2 * n:1 + p + 3 * n], pinf

    # the frozen runs, on ``threads`` (the C loop releases the GIL): the parameters' steps and, for
    # the quadratic sum's derivatives by each stretch's statistics, its statistics' (central
    # differences, exact: it is quadratic in them; a unit in lv, one steady standard deviation in
    # the state). Those also give the later stretches' starts by them: a stretch's statistics
    # reach the next one's start through the fold of its excess and its end state.
    sd = np.sqrt(np.clip(np.diag(pinf0), 1e-300, None))
    m_ = p + 2 * n
    cols = [(1 + j, 1.0) for j in range(p)] + [(1 + p + j, 1.0 / sd[j]) for j in range(n)] \
        + [(1 + p + n + j, sd[j]) for j in range(n)]

    def step_run(i, step):
        if step == 0.0:
            o, a, pi = frozen(sys0, stats, pinf0)
            return o, a, _steady_matrices(sys0, pi), value.logdet
        xx = x.copy()
        xx[i] += step
        sy = system(xx)
        o, a, pi = frozen(sy, stats)
        return o, a, _steady_matrices(sy, pi), known_start_logdet(sy, rr)

    def stat_run(s_, col, e):
        st = stats.copy()
        st[s_, col] += e
        return frozen(sys0, st, pinf0)

    stencil = []
    for i in range(k):
        lo, hi = bounds[i] if bounds is not None else (-np.inf, np.inf)
        up = h[i] if x[i] + h[i] <= hi else 0.0
        down = -h[i] if x[i] - h[i] >= lo else 0.0
        if up == down:
            return None
        stencil.append((up, down))
    pool = ThreadPoolExecutor(threads) if threads > 1 else None
    submit = pool.submit if pool else (lambda fn, *a: _Now(fn, *a))
    try:
        memo = {}
        steps = [(_submit_once(memo, submit, step_run, i if u else -1, u), _submit_once(memo, submit, step_run, i if d else -1, d))
                 for i, (u, d) in enumerate(stencil)]
        # (the state at the record's end reaches nothing; the weights of a last stretch that ends
        # the record come in closed form from the recorded run)
        last = spans[-1, 1] == N and out[6] == 1
        todo = [(s_, c, col, e) for s_ in range(nst) for c, (col, e) in enumerate(cols)
                if not (spans[s_, 1] == N and (c >= p + n or last))]
        stat_runs = [(s_, c, e, submit(stat_run, s_, col, e), submit(stat_run, s_, col, -e))
                     for s_, c, col, e in todo]
        w = np.zeros((nst, m_))
        if last:
            w[-1, :p + n] = stats[-1, 1 + p + 3 * n:1 + 2 * p + 4 * n]
        reach = np.zeros((nst, m_, nst, n))  # d a_start[s'] / d stat[s, c]
        for s_, c, e, fp, fm in stat_runs:
            (op, ap, _), (om, am, _) = fp.result(), fm.result()
            w[s_, c] = (op[1] - om[1]) / (2 * e)
            reach[s_, c] = (ap - am) / (2 * e)
        _, AG0, _, H0, Phi0 = _steady_matrices(sys0, pinf0)
        acc = np.zeros(p * p + 2 * p * n + n * n + 2 * n * p + n * n)
        lam0 = np.zeros((nst, n))
        H0c, Phi0c = (np.ascontiguousarray(a) for a in (H0, Phi0))
        J = int(sched[1])
        for s_ in range(nst - 1, -1, -1):  # the last stretch first: its start's weight goes to the earlier ones
            wt = np.ascontiguousarray(w[s_] + np.einsum("ctn,tn->c", reach[s_, :, s_ + 1:], lam0[s_ + 1:]))
            one = np.ascontiguousarray(np.concatenate([sched[:3], spans[s_]]))
            part = np.zeros_like(acc)
            status = adj(N, p, n, 1, one.ctypes.data, J, y.ctypes.data, centre.ctypes.data, astore.ctypes.data,
                         lvbuf.ctypes.data, H0c.ctypes.data, Phi0c.ctypes.data, wt.ctypes.data, part.ctypes.data,
                         lam0[s_:].ctypes.data)
            if status:
                return None
            acc += part
        sizes = [(p, p), (p, n), (n, n), (n, p), (n, p), (p, n), (n, n)]
        Ms, o = [], 0
        for r, c in sizes:
            Ms.append(acc[o:o + r * c].reshape(r, c))
            o += r * c
        Mcy, Mca, Mla, Mly, Mll, Mz1, Mz2 = Ms
        dlogdet = np.zeros(k)
        dquad = np.zeros(k)
        for i, ((up, down), (fu, fd)) in enumerate(zip(stencil, steps)):
            (op, ap, mp, lp), (om, am, mm_, lm) = fu.result(), fd.result()
            span = up - down
            dA, dAG, dLi, dH, dPhi = ((a - b) / span for a, b in zip(mp, mm_))
            dlogdet[i] = (lp - lm) / span
            dquad[i] = ((op[1] - om[1]) / span + np.sum(Mcy * dLi) - np.sum(Mca * dH)
                        + np.sum(Mla * (dA - AG0 @ dH)) + np.sum(Mly * (AG0 @ dLi)) + np.sum(Mll * dAG)
                        + np.sum(Mz1 * dH) + np.sum(Mz2 * dPhi) + np.sum(lam0 * (ap - am)) / span)
    except INVALID_SYSTEM:
        return None
    finally:
        if pool:
            pool.shutdown(wait=True, cancel_futures=True)
    return Gradient(value, dlogdet, dquad)


INVALID_SYSTEM = (ParameterError, np.linalg.LinAlgError, ValueError, FloatingPointError, OverflowError)
"""What a system at a difference step raises where it is not valid (the model's own errors among
them: see :func:`gradient`'s callers)."""


def without_offsets(sys: Discrete) -> Discrete:
    """``sys`` with its offsets known (removed from beta): for a record from which they were
    subtracted."""
    from dataclasses import replace
    return replace(sys, X0=sys.X0[:, :sys.d1], D=sys.D[:, :sys.d1])


def innovations(y, sys: Discrete) -> tuple[np.ndarray, np.ndarray, LogLik]:
    """Each channel's normalised innovations (N, p) with the offsets at their estimate (the record
    less them, run again), the offsets (p,) and the first run's :class:`LogLik`."""
    first = loglike(y, sys)
    off = np.zeros(sys.C.shape[0])
    if sys.D.shape[1] > sys.d1:
        off = sys.D[:, sys.d1:] @ first.offsets
    second = loglike(np.asarray(y, float) - off, without_offsets(sys), keep=True)
    return second.innovations, off, first


def spectrum(sys: Discrete, freqs, fs: float) -> np.ndarray:
    """The record's one-sided PSD the model expects per channel [unit^2/Hz], shape (len(freqs), p).

    ``2 / fs [C (z - A)^-1 Q (z - A)^-H C' + diag(R)]`` at ``z = exp(2 pi i f / fs)`` for
    ``0 < f <= fs / 2`` [Hz]: the sampled model's own spectrum, aliasing included; the offsets
    (constants) have none away from zero frequency.
    """
    f = np.asarray(freqs, float)
    n = sys.A.shape[0]
    out = np.empty((len(f), len(sys.channels)))
    for lo in range(0, len(f), 2048):
        z = np.exp(2j * np.pi * f[lo:lo + 2048] / fs)
        M = z[:, None, None] * np.eye(n) - sys.A[None]
        G = np.linalg.solve(np.swapaxes(M, 1, 2), np.broadcast_to(sys.C.T, (len(z),) + sys.C.T.shape))
        G = np.swapaxes(G, 1, 2)  # C (z - A)^-1, shape (nf, p, n)
        out[lo:lo + 2048] = np.einsum("fpn,nm,fpm->fp", G, sys.Q, G.conj()).real + sys.R[None, :]
    return 2.0 * out / fs
