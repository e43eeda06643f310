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

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize
from scipy.special import digamma

from . import fastlik
from .spectral import Spectra, apparent_hz, mode_kernels, within_cauchy_schwarz

BIN_CORRELATION = 1.0 + 2.0 * (4.0 / 9.0 + 1.0 / 36.0)
"""Variance inflation of sums over neighbouring Hann bins (see the module docstring)."""
TRACE = False
UNSEEN = 1e-6
"""Least Fisher information of a phase or pair angle (per unit^2) for a scoring step to move it: a
mode whose mirror pole is far away has a coherent phase the record cannot see, and the step of a
round-off gradient over a round-off information threw it from bound to bound, holding the
Levenberg-Marquardt damping at 10 for every other parameter (30 steps, linear convergence)."""
NULL_EIGENVALUE = 1e-8
"""Eigenvalues of the unit-diagonal Fisher matrix below this are directions the record does not see."""
SCORING_STEPS = 30
"""Fisher-scoring steps of a nuisance fit before L-BFGS-B takes over (:meth:`Whittle._fit`)."""
LOG_FLOOR = -60.0
"""Lowest log power of a mode's nuisance (a mode with no line in the data goes there)."""
FORGETS = 5.0
"""A mode forgets its start within a segment when its amplitude falls by e^-FORGETS over one
(:meth:`Whittle.stationary`)."""
RINGING_RATIO = 10.0
"""A line rings down (its carried-in power stays free) when one segment holds more than this times
the median segment's power about it in some channel (:attr:`peterfmu.spectral.Spectra.ringing`). A
stationary line's segment power over 9 bins scatters as a Gamma of ~4.6 degrees of freedom (9 Hann
bins / 1.94): above 10 x its median with odds ~1e-9 per segment and channel."""


@dataclass
class Modal:
    """The physical content of a linear model as the spectra see it.

    Attributes
    ----------
    freqs_hz : ndarray, shape (m,)
        Where each mode's line appears in the sampled record [Hz]: its frequency folded into
        [0, fs / 2] (:func:`peterfmu.spectral.apparent_hz`; a bounce at 8.46 Hz sampled at 4 Hz
        stands at 0.46 Hz). Lines, bins and pairs are matched on these.
    poles : ndarray, shape (m,)
        Discrete-time poles exp(lambda / fs).
    vectors : ndarray, shape (nc, m)
        Readout of each mode in the scaled channels, unit norm (complex: phases between channels).
    kappa : ndarray, shape (m,)
        E[e^2] / E|e|^2 of each mode's innovation from white forces and torques (|kappa| = 1 for an
        undamped mode: every input reaches it with the same phase).
    physical_hz : ndarray, shape (m,)
        Mode frequencies [Hz] (positive imaginary parts of the continuous poles / 2 pi).
    cache : dict
        What the likelihood derives from these alone (the mode pairs, the channel patterns), kept
        with them: a nuisance fit evaluates the likelihood of one Modal hundreds of times.
    """

    freqs_hz: np.ndarray
    poles: np.ndarray
    vectors: np.ndarray
    kappa: np.ndarray
    physical_hz: np.ndarray = None
    cache: dict = field(default_factory=dict, repr=False, compare=False)


def modal(lin, spectra: Spectra, channel_index) -> Modal:
    """Poles and readout vectors of ``lin`` for the channels of ``spectra``."""
    A, B, C, _ = lin.state_space()
    lam, V = np.linalg.eig(A)
    keep = np.flatnonzero(lam.imag > 0)
    keep = keep[np.argsort(lam[keep].imag)]
    drive = np.linalg.solve(V, B / np.abs(B).max(axis=0))[keep]  # modal innovation per unit input
    kappa = np.sum(drive ** 2, axis=1) / np.sum(np.abs(drive) ** 2, axis=1)
    lam, V = lam[keep], V[:, keep]
    # the innovation over one sample is the force integrated through exp(lambda u): its coherence
    # with the mirror pole's is discounted (at 1 Hz the folded bounce's, to 0.01; the skirt of its
    # mirror covers the band and the true model's z error in 0.1-1 Hz was 1.74)
    kappa = kappa * sample_coherence(lam, spectra.fs)
    c = (C[channel_index] @ V) / spectra.scale[:, None]
    norm = np.linalg.norm(c, axis=0)
    c = c / np.where(norm > 0, norm, 1.0)
    f = lam.imag / (2 * np.pi)
    mu = np.exp(lam / spectra.fs)
    # a mode between fs/2 and fs (mod fs) stands in the record at the alias of its mirror pole: it
    # is carried by that pole (conjugate pole, readout and kappa; the pair is the same, and so is
    # S), so that each mode's own kernel is the one at its line (the cold starts read a mode's power
    # off it: from the mirror's tiny kernel they took 1e16 and S lost definiteness, 12 h at 1 Hz)
    flip = np.angle(mu) < 0
    mu, c, kappa = np.where(flip, mu.conj(), mu), np.where(flip, c.conj(), c), np.where(flip, kappa.conj(), kappa)
    return Modal(apparent_hz(f, spectra.fs), mu, c, kappa, f)


def mode_frequencies(lin, spectra: Spectra) -> np.ndarray:
    """``modal(lin, spectra, ...).freqs_hz`` from the eigenvalues alone (no eigenvectors, readouts
    or innovations: a search that only places the lines needs no more, at a third of the cost)."""
    lam = np.linalg.eigvals(lin.state_space()[0])
    return apparent_hz(np.sort(lam.imag[lam.imag > 0]) / (2 * np.pi), spectra.fs)


def _integral(a, T):
    """int_0^T exp(a u) du for complex a (T where a T vanishes)."""
    a = np.asarray(a, complex)
    small = np.abs(a * T) < 1e-8
    return np.where(small, T * (1 + a * T / 2), np.expm1(np.where(small, 1.0, a * T)) / np.where(small, 1.0, a))


def sample_coherence(lam, fs):
    """Factor on kappa from a white force integrated over one sample T = 1 / fs: a mode's innovation
    is e = int_0^T exp(lambda u) b dW, so E[e^2] / E|e|^2 = kappa int exp(2 lambda u) du /
    int exp(2 Re(lambda) u) du (for an undamped mode exp(i omega T) sin(omega T) / (omega T))."""
    T = 1.0 / fs
    return _integral(2 * np.asarray(lam), T) / _integral(2 * np.asarray(lam).real, T).real


PAIR_BINS = 8.0
"""Modes closer than this many bins of the segment DFT get a correlation of their carried-in
amplitudes (:class:`NuisanceFit`). Where their main lobes overlap (a few bins) the correlation is
what keeps a coherent oscillation of a degenerate pair from looking like two independent ones.
For every pair of modes the Cholesky parametrization is ill-conditioned (a mode's power can
move into another mode's latent amplitude), so the pairs stop here; the likelihood steps where a
pair crosses 8 bins, by a term that is ~1e-4 of the lines' own power in the bins between them."""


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
    pair : ndarray, shape (2, npairs)
        (chi, psi) of each close mode pair (i, j) (:meth:`Whittle.pairs`): their carried-in
        covariance is p_i v v^H + p_j v' v'^H with the unit vectors v = (cos chi, e^(i psi) sin chi)
        and v' = (-e^(-i psi) sin chi, cos chi). So p_i and p_j are the powers along the principal
        axes of the pair's carried-in motion and (chi, psi) its orientation and ellipticity; a
        coherent oscillation (rank one in any basis) is p_j -> 0. Without it a degenerate pair
        (the ideal swing) could only hold independent powers along whatever basis the model's
        eigenvectors happen to have, and an effect that only turns that basis towards the
        record's swing ellipse would "explain" the record.
    """

    loglike: float
    log_p: np.ndarray
    log_s2: np.ndarray
    log_noise: np.ndarray
    phase: np.ndarray
    pair: np.ndarray = None

    def __post_init__(self):
        if self.pair is None:
            self.pair = np.zeros((2, 0))

    def vector(self) -> np.ndarray:
        """The parameters in the order of :meth:`Whittle.loglike`'s gradient."""
        return np.concatenate([self.log_p, self.log_s2, self.log_noise, self.phase.ravel(), self.pair.ravel()])

    def with_vector(self, x, loglike=0.0) -> "NuisanceFit":
        """The inverse of :meth:`vector` (the shapes taken from this fit)."""
        nm, nc, npair = len(self.log_p), len(self.log_noise), self.pair.shape[1]
        k = 2 * nm + nc
        return NuisanceFit(loglike, x[:nm], x[nm:2 * nm], x[2 * nm:k], x[k:k + 2 * nm].reshape(2, nm),
                           x[k + 2 * nm:k + 2 * nm + 2 * npair].reshape(2, npair))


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
        self.frozen = None  # a decision of stationary() held while a fit's neighbourhood is probed
        self.trace = np.einsum("bii->b", self.P).real
        self._P = fastlik.Arrays(P=(self.P, complex))  # (for the native likelihood)
        self._rest_terms = (None, 0.0, 0.0)

    def kernels(self, m: Modal, bins=None):
        """Line-shape kernels of each mode at the active bins (or at ``bins``): for a mode that
        forgets its start within a segment and whose line is stationary (:meth:`stationary`), the
        driven kernels are the stationary ones, the start's variance s2 / (1 - |mu|^2) and its mean
        square kappa s2 / (1 - mu^2) ringing down through the window, added to the response during
        the segment (spectral module docstring): its carried-in power ``p`` is then what a ringdown
        brings on top, held at zero (:meth:`held`)."""
        ker = mode_kernels(m.poles, self.bins if bins is None else bins, self.s.nperseg)
        st = self.stationary(m)
        if st.any():
            mu = m.poles[st]
            g = 1.0 / (1.0 - np.abs(mu) ** 2)
            ker.driven[:, st] += g * ker.ringdown[:, st]
            ker.driven_image[:, st] += g * ker.ringdown_image[:, st]
            ker.cross[:, st] = within_cauchy_schwarz(ker.cross[:, st] + ker.ringdown_cross[:, st] / (1.0 - mu ** 2),
                                                     ker.driven[:, st], ker.driven_image[:, st])
        return ker

    def stationary(self, m: Modal) -> np.ndarray:
        """Modes (bool, shape (m,)) whose start in each segment is the stationary state of their
        excitation: they forget their start within a segment (amplitude down by e^-:data:`FORGETS`),
        and no segment holds more than :data:`RINGING_RATIO` times the median segment's power about
        their line in any channel (a ringdown, a kick, sits in one or two segments).

        Why it matters: a free carried-in power of such a mode enters at the window's quiet start, so
        only a ringing thousands of times its stationary level shows, and then as a line narrower
        than the mode's own (a decay t^2 exp(-t / tau) under the window's rise); on a noise-driven
        record that free shape let a too-wide mode fit the line core (swing loss 0.005 came out 0.0091
        +- 0.0027 over six seeds; the free power, e^7 times the stationary one, gained 37-42 at 0.009
        and 1-2 at the truth).

        The price: the profile likelihood steps at the loss where a mode starts to forget its start
        (0.0017 for the swing in 1600 s segments). Tried and not kept: holding every damped mode
        (a search from zero loss then stalled where the undamped mode's free power met the damped
        one's held power), and a cap on the carried-in power falling smoothly with the decay (a
        torsion loss the record cannot see, 1e-5 of a bin wide, then wandered to 0.08: the new
        coherent start gave its flat profile a slope)."""
        key = ("stationary", self.s.df)
        if key not in m.cache:
            m.cache[key] = self._stationary(m)
        return m.cache[key]

    def _stationary(self, m):
        out = np.zeros(len(m.poles), bool)
        ringing = self.s.ringing
        if ringing is None:
            return out  # too few segments to tell a ringdown from scatter: the power stays free
        if self.frozen is not None and len(self.frozen) == len(m.poles):
            # a decision held (:meth:`peterfmu.compare.Problem.frozen`), where a stationary state exists
            return self.frozen & (1.0 - np.abs(m.poles) ** self.s.nperseg > 1e-6)
        forgets = np.abs(m.poles) ** self.s.nperseg < np.exp(-FORGETS)
        for k in np.flatnonzero(forgets):
            b = int(round(m.freqs_hz[k] / self.s.df)) - self.s.first_bin
            # a line outside the record's band has nothing to ring there
            out[k] = not (0 <= b < len(ringing)) or ringing[b] <= RINGING_RATIO
        return out

    def held(self, m: Modal, nf_shape) -> np.ndarray:
        """Nuisance parameters (bool over ``nf.vector()``) held by the model, not fitted: the
        carried-in power (at :data:`LOG_FLOOR`) and its phase of each :meth:`stationary` mode, and
        the angles of a pair with such a member (they would bring its carried-in power back through
        its partner's latent vector). ``nf_shape``: (number of modes, of channels, of pairs)."""
        nm, nc, npair = nf_shape
        st = self.stationary(m)
        out = np.zeros(4 * nm + nc + 2 * npair, bool)
        if st.any():
            out[:nm] = st
            k = 2 * nm + nc
            out[k:k + nm] = out[k + nm:k + 2 * nm] = st
            if npair:
                lo, hi = self.pairs(m)
                either = st[lo] | st[hi]
                k += 2 * nm
                out[k:k + npair] = out[k + npair:k + 2 * npair] = either
        return out

    def pairs(self, m: Modal) -> np.ndarray:
        """Index pairs (2, npairs) of modes closer than :data:`PAIR_BINS` bins, whose carried-in
        amplitudes get a correlation: the closest pairs first, each mode in one pair at most."""
        key = ("pairs", self.s.df)
        if key not in m.cache:
            m.cache[key] = self._pairs(m.freqs_hz)
        return m.cache[key]

    def _pairs(self, f):
        i, j = np.triu_indices(len(f), 1)
        gap = np.abs(f[i] - f[j])
        used, out = set(), []
        for k in np.argsort(gap, kind="stable"):
            if gap[k] < PAIR_BINS * self.s.df and i[k] not in used and j[k] not in used:
                used |= {i[k], j[k]}
                out.append((i[k], j[k]))
        return np.array(out, dtype=int).T.reshape(2, -1)

    def zero(self, m: Modal, log_p, log_s2, log_noise) -> NuisanceFit:
        """A nuisance with no coherent parts and no pair correlation."""
        nm = len(m.poles)
        return NuisanceFit(0.0, np.asarray(log_p, float), np.asarray(log_s2, float),
                           np.asarray(log_noise, float), np.zeros((2, nm)), np.zeros((2, self.pairs(m).shape[1])))

    @staticmethod
    def _outer(m: Modal):
        """Flattened channel patterns (m, nc*nc): c c^H, conj(c) c^T and c c^T of each mode."""
        if "outer" not in m.cache:
            c = m.vectors.T
            m.cache["outer"] = (np.einsum("mi,mj->mij", c, c.conj()).reshape(len(c), -1),
                                np.einsum("mi,mj->mij", c.conj(), c).reshape(len(c), -1),
                                np.einsum("mi,mj->mij", c, c).reshape(len(c), -1))
        return m.cache["outer"]

    def expected(self, m: Modal, ker, nf: NuisanceFit, outer=None):
        """Expected Welch matrices S_b at the bins of ``ker`` under the nuisance ``nf``: per mode,
        carried-in power and excitation through the line shapes, into the channels by the mode's
        readout vector c (c c^H for the mode, its conjugate for the mirror pole, c c^T for their
        coherent part), the carried-in cross power of unresolved pairs (c_i c_j^H), plus white
        sensor noise."""
        o1, o2, o3 = outer or self._outer(m)
        p, s2 = np.exp(nf.log_p), np.exp(nf.log_s2)
        members, U, Ui = self._latent(m, ker, nf)
        solo = np.ones(len(p))
        solo[members] = 0.0  # the carried-in power of paired modes enters through their latent vectors
        e1 = ker.ringdown * (p * solo) + ker.driven * s2
        e2 = ker.ringdown_image * (p * solo) + ker.driven_image * s2
        # mean a_0^2 of the carried-in oscillation: r = p (u + i v) / sqrt(1 + u^2 + v^2)
        x = ker.cross * (m.kappa * s2) + ker.ringdown_cross * _coherent(p, nf.phase)[0]
        nc = m.vectors.shape[0]
        X = (x @ o3).reshape(-1, nc, nc)
        S = (e1 @ o1 + e2 @ o2).reshape(-1, nc, nc) + X + X.conj().transpose(0, 2, 1)
        if len(members):
            pm = p[members]
            S += np.einsum("bim,bjm,m->bij", U, U.conj(), pm) + np.einsum("bim,bjm,m->bij", Ui, Ui.conj(), pm)
        idx = np.arange(nc)
        S[:, idx, idx] += np.exp(nf.log_noise) * self.wp
        return S

    def _latent(self, m: Modal, ker, nf: NuisanceFit, derivative=False):
        """The paired modes (i, j of each pair in turn) and their latent vectors (nb, nc, 2 npairs)
        for the mode and its mirror pole: the carried-in covariance of a pair is
        p_i v v^H + p_j v' v'^H with v = (cos chi, e^(i psi) sin chi), v' = (-e^(-i psi) sin chi,
        cos chi) (see :class:`NuisanceFit`), so u = v_1 D_i c_i + v_2 D_j c_j. With ``derivative``
        also d/dchi and d/dpsi of U and Ui (each (2, nb, nc, 2 npairs))."""
        lo, hi = self.pairs(m)
        key = ("members", self.s.df)
        if key not in m.cache:
            m.cache[key] = np.ravel(np.column_stack([lo, hi])).astype(int)
        members = m.cache[key]
        if not len(members):
            return (members, None, None) + ((None, None) if derivative else ())
        chi, psi = nf.pair
        c, s_, e = np.cos(chi), np.sin(chi), np.exp(1j * psi)
        # rows: coefficient of mode i, of mode j; columns: latent a (power p_i), latent b (power p_j)
        V = np.array([[c, -s_ / e], [e * s_, c]])            # (2, 2, npairs)
        dchi = np.array([[-s_, -c / e], [e * c, -s_]])
        dpsi = np.array([[0 * c, 1j * s_ / e], [1j * e * s_, 0 * c]])

        # column 2 k + col of U is coef[0, col, k] D_i + coef[1, col, k] D_j for the pair k = (i, j)
        Dc = ker.amplitude[:, None, :] * m.vectors[None, :, :]
        Di = ker.amplitude_image[:, None, :] * m.vectors.conj()[None, :, :]
        i2, j2 = np.repeat(lo, 2), np.repeat(hi, 2)
        Dci, Dcj, Dii, Dij = Dc[:, :, i2], Dc[:, :, j2], Di[:, :, i2], Di[:, :, j2]

        def build(coef):
            a, b = coef[0].T.ravel(), coef[1].T.ravel()
            return a * Dci + b * Dcj, np.conj(a) * Dii + np.conj(b) * Dij

        U, Ui = build(V)
        if not derivative:
            return members, U, Ui
        (Uc, Uic), (Up, Uip) = build(dchi), build(dpsi)
        return members, U, Ui, (Uc, Up), (Uic, Uip)

    def _entries(self, m: Modal, ker, nf: NuisanceFit, derivative=False):
        """S_b = V M_b V^H for the native likelihood (:mod:`peterfmu.fastlik`), term by term as in
        :meth:`expected`: each nonzero entry of M_b is a coefficient (from the nuisance) times a
        column of the kernel table (the line shapes, kept with the kernels). M: ringdown p and
        driven s2 on c c^H and conj(c) c^T, the driven and carried-in cross terms on c c^T and their
        conjugates on conj(c) c^H, the sensor noise, and each pair's p u u^H (u its latent vectors,
        a D_i c_i + b D_j c_j, and their mirror; :data:`_PAIR_ENTRIES`). Returns the basis V =
        (c_1..c_m, conj(c_1)..conj(c_m), the channels' unit vectors) with the entries' rows, columns
        and table columns (``fastlik.Arrays``, kept with the model), the table, and the entries'
        coefficients (computed in C: ``pf_coefficients`` of ``native/whittle.c``); with
        ``derivative`` also those of dM_b / dx_k's entries, in the order of :func:`_entry_index`
        (sorted by parameter k, as in :meth:`derivatives`)."""
        basis, idx = self._entry_layout(m)
        if not hasattr(ker, "table"):  # (kept with the kernels: the same for every nuisance)
            lo, hi = self.pairs(m)
            ker.table = fastlik.Arrays(kt=(_kernel_table(ker, lo, hi), complex))
        mcoef, dcoef = fastlik.coefficients(len(m.poles), m.vectors.shape[0], basis.members, nf.vector(), m.kappa,
                                            self.wp, basis.order if derivative else None)
        return (basis, ker.table, mcoef) + ((dcoef,) if derivative else ())

    def scores(self, m: Modal, ker, nf: NuisanceFit, P):
        """Per-bin log det S + tr(S^-1 P) (nb,) and the diagonal of S (nb, nc) at the bins of
        ``ker``, from the native likelihood (:func:`peterfmu.fastlik.whittle_terms`; ``P``: the
        Welch matrices at those bins as ``fastlik.Arrays``), without forming S in numpy: the
        diagonal is the entries' values times |V| products, sum_e coef_e kt[b, mk_e] V[i, mr_e]
        conj(V[i, mc_e]). None where the library is not available. Raises
        numpy.linalg.LinAlgError where an S is not positive definite."""
        if fastlik.native() is None:
            return None
        basis, table, mcoef = self._entries(m, ker, nf)
        terms = fastlik.whittle_terms(basis, table, mcoef, P)[0]
        V = basis.V
        G = np.zeros((table.kt.shape[1], V.shape[0]), complex)
        np.add.at(G, basis.mk, mcoef[:, None] * (V[:, basis.mr] * V[:, basis.mc].conj()).T)
        return terms, (table.kt @ G).real

    def _entry_layout(self, m: Modal):
        """The basis and :class:`_EntryIndex` of :meth:`_entries` for ``m`` (kept with the model)."""
        key = ("entries", self.s.df)
        if key not in m.cache:
            lo, hi = self.pairs(m)
            nc = m.vectors.shape[0]
            idx = _entry_index(len(m.poles), nc, lo, hi)
            c = m.vectors
            basis = fastlik.Arrays(V=(np.hstack([c, c.conj(), np.eye(nc)]), complex), mr=(idx.mr, np.intc),
                                   mc=(idx.mc, np.intc), mk=(idx.mk, np.intc), members=(idx.members, np.intc),
                                   order=(idx.order, np.intc))
            m.cache[key] = (basis, idx)
        return m.cache[key]

    def _native_ll(self, terms, nf):
        """The log-likelihood from the C loop's per-bin terms, with the noise-only bins' share (its
        two sums kept for the last sensor noise: a line-core fit holds it)."""
        key = nf.log_noise.tobytes()
        if self._rest_terms[0] != key:
            noise = np.exp(nf.log_noise) * self.wp
            self._rest_terms = (key, self.n_rest * np.sum(np.log(noise)), np.sum(self.rest_diag / noise))
        _, a, b = self._rest_terms
        return -self.weight * (np.sum(terms) + a + b)

    def parts(self, m: Modal, ker, nf: NuisanceFit, outer=None):
        """Log-likelihood with the expected matrices S and their inverses it was computed from
        (for :meth:`loglike`'s ``parts``; None for both from the native likelihood)."""
        if fastlik.native() is not None:
            terms, _, _ = fastlik.whittle_terms(*self._entries(m, ker, nf), self._P)
            return self._native_ll(terms, nf), None, None
        S = self.expected(m, ker, nf, outer or self._outer(m))
        L = np.linalg.cholesky(S)
        logdet = 2.0 * np.sum(np.log(np.abs(np.einsum("bii->bi", L))), axis=1)
        Sinv = np.linalg.inv(S)
        quad = np.sum(Sinv * self.P.transpose(0, 2, 1), axis=(1, 2)).real
        noise = np.exp(nf.log_noise) * self.wp
        ll = -self.weight * (np.sum(logdet + quad)
                             + self.n_rest * np.sum(np.log(noise)) + np.sum(self.rest_diag / noise))
        return ll, S, Sinv

    def loglike(self, m: Modal, ker, nf: NuisanceFit, grad=False, outer=None, fisher=False, rows=None,
                parts=None, lazy=False):
        """Log-likelihood; with ``grad`` also its gradient in ``nf.vector()`` (the log powers, log
        noise, phase, pair); with ``fisher`` also the Fisher information in the same parameters,
        F_kl = (nu / c) sum_b Re tr(S^-1 dS_k S^-1 dS_l) (plus the noise-only bins' share). ``rows``
        (bool mask; default all): the gradient and the Fisher information on these parameters only,
        zero elsewhere (a held sensor noise needs neither).
        ``parts``: :meth:`parts` at this ``nf`` already computed (a scoring step's accepted trial).
        ``lazy``: the Fisher information as a function that computes it when called (a scoring
        step that ends the fit never needs it: a third of a full-band step's cost)."""
        if fastlik.native() is not None:
            return self._native_loglike(m, ker, nf, grad, fisher, rows, parts, lazy)
        outer = outer or self._outer(m)
        ll, S, Sinv = parts or self.parts(m, ker, nf, outer)
        if not (grad or fisher):
            return ll
        noise = np.exp(nf.log_noise) * self.wp
        nb, nc = S.shape[0], S.shape[1]
        dS = self.derivatives(m, ker, nf, outer)
        G = Sinv - Sinv @ self.P @ Sinv  # d(logdet + tr(S^-1 P)) / dS: d = tr(G dS)
        # (a matrix-vector product is 7 x faster but sums in another order: at a cold start, where S
        # spans 13 decades, the gradient of a faint mode is round-off either way, and the fits then
        # end elsewhere within their tolerance, 0.08 lower on the benchmark record's line cores)
        g = -self.weight * np.einsum("bij,kbji->k", G, dS).real
        nm = len(m.poles)
        k_noise = slice(2 * nm, 2 * nm + nc)
        g[k_noise] -= self._rest_gradient(noise)
        if rows is not None:
            g = np.where(rows, g, 0.0)
        if not fisher:
            return ll, g
        if lazy:
            return ll, g, lambda: self._fisher(dS, Sinv, rows, nm, k_noise)
        return ll, g, self._fisher(dS, Sinv, rows, nm, k_noise)

    def _native_loglike(self, m, ker, nf, grad, fisher, rows, parts, lazy):
        """:meth:`loglike` from the native likelihood (:mod:`peterfmu.fastlik`)."""
        if not (grad or fisher):
            return parts[0] if parts is not None else self.parts(m, ker, nf)[0]
        basis, table, mcoef, dcoef = self._entries(m, ker, nf, derivative=True)
        nm, nc = len(m.poles), m.vectors.shape[0]
        npar = len(nf.vector())
        r = np.ones(npar, bool) if rows is None else np.asarray(rows, bool)
        # the entries of the parameters in r only (not a held sensor noise, held modes), numbered
        # within r: K and the gradient come out for those alone
        key = ("rows", self.s.df, r.tobytes())
        if key not in m.cache:
            idx = self._entry_layout(m)[1]
            sel = np.flatnonzero(r[idx.dk])
            m.cache[key] = (sel, fastlik.Arrays(dk=((np.cumsum(r) - 1)[idx.dk[sel]], np.intc), dr=(idx.dr[sel], np.intc),
                                                dc=(idx.dc[sel], np.intc), dkk=(idx.dkk[sel], np.intc)))
        sel, index = m.cache[key]
        terms, kr, q = fastlik.whittle_terms(basis, table, mcoef, self._P, dcoef if r.all() else dcoef[sel], index,
                                             int(r.sum()))
        ll = self._native_ll(terms, nf)
        noise = np.exp(nf.log_noise) * self.wp
        g = np.zeros(npar)
        g[r] = -self.weight * (kr @ q)
        k_noise = slice(2 * nm, 2 * nm + nc)
        g[k_noise] -= self._rest_gradient(noise)
        g[~r] = 0.0
        if not fisher:
            return ll, g

        def information():
            F = np.zeros((npar, npar))
            F[np.ix_(r, r)] = self.weight * (kr @ kr.T)
            return self._add_rest_information(F, r, nm, k_noise)
        return (ll, g, information) if lazy else (ll, g, information())

    def _fisher(self, dS, Sinv, rows, nm, k_noise):
        """The Fisher information of :meth:`loglike` from its dS and S^-1."""
        rows = np.ones(len(dS), bool) if rows is None else np.asarray(rows, bool)
        J = Sinv[None] @ (dS if rows.all() else dS[rows])
        # Re tr(J_k J_l) = Re sum J_k[b, i, j] J_l[b, j, i], as one real product: a complex pair
        # (a, b) viewed as reals is [Re a, Im a] . [Re b, -Im b] (half the flops of the complex one)
        Jr = J.reshape(len(J), -1).view(np.float64)
        # (written in C order at once: the transposed view's conjugate was copied a second time)
        Tr = np.conj(J.transpose(0, 1, 3, 2), order="C").reshape(len(J), -1).view(np.float64)
        F = np.zeros((len(dS), len(dS)))
        F[np.ix_(rows, rows)] = self.weight * (Jr @ Tr.T)
        return self._add_rest_information(F, rows, nm, k_noise)

    def _rest_gradient(self, noise):
        """The noise-only bins' share of -d loglike / d log noise (``noise``: variance x window power)."""
        return self.weight * (self.n_rest - self.rest_diag / noise)

    def _add_rest_information(self, F, rows, nm, k_noise):
        """``F`` with the noise-only bins' share on the sensor-noise diagonal (of the ``rows`` kept)."""
        noise_rows = np.flatnonzero(rows[k_noise]) + 2 * nm
        F[noise_rows, noise_rows] += self.weight * self.n_rest
        return F

    def derivatives(self, m: Modal, ker, nf: NuisanceFit, outer=None):
        """dS_b / dx_k for x = ``nf.vector()`` (shape (npar, nb, nc, nc)): what each nuisance
        parameter adds to the expected matrices (:meth:`expected`, term by term).

        Per mode every term is a kernel times one of four fixed patterns, c c^H, conj(c) c^T,
        c c^T and its conjugate transpose, so the mode blocks are one small matrix product."""
        o1, o2, o3 = outer or self._outer(m)
        nm, nc = len(m.poles), m.vectors.shape[0]
        nb = ker.ringdown.shape[0]
        p, s2 = np.exp(nf.log_p), np.exp(nf.log_s2)
        members, U, Ui, dU, dUi = self._latent(m, ker, nf, derivative=True)
        npair = len(members) // 2
        solo = np.ones(nm)
        solo[members] = 0.0
        r, dr_du, dr_dv = _coherent(p, nf.phase)
        if "basis" not in m.cache:
            C3h = o3.reshape(nm, nc, nc).conj().transpose(0, 2, 1).reshape(nm, -1)
            m.cache["basis"] = np.stack([o1, o2, o3, C3h], axis=1)    # (nm, 4 patterns, nc*nc)
        basis = m.cache["basis"]
        co = np.zeros((4, nm, nb, 4), dtype=complex)                   # log p, log s2, u, v
        rc = ker.ringdown_cross
        co[0, :, :, 0], co[0, :, :, 1] = (ker.ringdown * (p * solo)).T, (ker.ringdown_image * (p * solo)).T
        co[1, :, :, 0], co[1, :, :, 1] = (ker.driven * s2).T, (ker.driven_image * s2).T
        for kind, k in ((0, rc * r), (1, ker.cross * (m.kappa * s2)), (2, rc * dr_du), (3, rc * dr_dv)):
            co[kind, :, :, 2], co[kind, :, :, 3] = k.T, np.conj(k).T
        out = np.empty((4 * nm + nc + 2 * npair, nb, nc * nc), dtype=complex)
        np.matmul(co[:2], basis[None], out=out[:2 * nm].reshape(2, nm, nb, -1))
        np.matmul(co[2:], basis[None], out=out[2 * nm + nc:4 * nm + nc].reshape(2, nm, nb, -1))
        out[2 * nm:2 * nm + nc] = 0.0
        diag = np.arange(nc) * (nc + 1)
        out[2 * nm + np.arange(nc), :, diag] = (np.exp(nf.log_noise) * self.wp)[:, None]
        if npair:
            def outer_cols(A, B):  # (nb, nc, k), (nb, nc, k) -> (k, nb, nc*nc): A_k B_k^H per bin
                return (A.transpose(2, 0, 1)[..., :, None] * B.conj().transpose(2, 0, 1)[..., None, :]).reshape(
                    A.shape[2], nb, -1)

            pm = p[members][:, None, None]
            out[members] += pm * (outer_cols(U, U) + outer_cols(Ui, Ui))
            for t in range(2):  # chi, psi: S gains sum_k p_k (u_k u_k^H + u'_k u'_k^H)
                X = (pm * (outer_cols(dU[t], U) + outer_cols(dUi[t], Ui))).reshape(-1, nb, nc, nc)
                X = X + np.conj(np.swapaxes(X, -1, -2))
                k0 = 4 * nm + nc + t * npair
                out[k0:k0 + npair] = (X[0::2] + X[1::2]).reshape(npair, nb, -1)
        return out.reshape(-1, nb, nc, nc)

    def initial(self, m: Modal, ker):
        """Starting nuisance: noise from the quiet bins, each mode's power from its tallest bin."""
        noise = self.floor / self.wp
        excess = np.clip(self.trace - np.sum(noise) * self.wp, 0.0, None)

        def tallest(k):  # the power per unit kernel k that fills the tallest excess under its line
            return np.maximum(np.max(excess[:, None] / np.maximum(k, 1e-300) * (k > 0.1 * k.max(axis=0)), axis=0),
                              np.exp(LOG_FLOOR))

        p = tallest(ker.ringdown)
        s2 = p * 1e-6
        st = self.stationary(m)
        if st.any():  # held at the floor, their line comes from the stationary driven kernel
            s2[st] = tallest(ker.driven[:, st])
            p[st] = np.exp(LOG_FLOOR)
        return np.log(p), np.log(s2), np.log(noise)

    def fit_nuisance(self, m: Modal, start=None, tol: float = 1e-3, noise=None, retry=True) -> NuisanceFit:
        """Maximise the likelihood over the nuisance parameters (L-BFGS-B in their logs); with
        ``noise`` (log sensor noise) given, over the modes' parameters only. ``start``: a
        :class:`NuisanceFit` (of this or a similar model) or None. ``retry``: with a start in which
        some mode's power sits far below its own estimate, fit once more with those raised and
        keep the better (for a start from another model; a start from this model's own line-core
        fit left them there itself)."""
        ker = self.kernels(m)
        ip, is2, inoise = self.initial(m, ker)
        npair = self.pairs(m).shape[1]
        if start is not None and len(start.log_p) != len(m.poles):
            start = None  # a start from a model with other modes (one stopped oscillating): cold
        if start is None:  # cold: the modes against the quiet-bin noise first, then everything
            x = self.zero(m, ip, np.where(self.stationary(m), is2, ip - 14.0), inoise if noise is None else noise)
            if noise is None:
                x = self._fit(m, ker, x, tol, fixed_noise=True)
        else:
            pair = start.pair if start.pair.shape[1] == npair else np.zeros((2, npair))
            x = NuisanceFit(0.0, start.log_p, start.log_s2,
                            start.log_noise if noise is None else np.asarray(noise), start.phase, pair)
        try:
            fit = self._fit(m, ker, x, tol, fixed_noise=noise is not None)
            if retry and start is not None and np.any(start.log_p < ip - 3.0):
                # a mode whose power sat at the floor in a start from another model may be needed
                # here: try again with no mode far below its own estimate, keep the better (the
                # fit of a model from its own line-core fit gained at most 3.3 from it, and mostly
                # +-0.005, in 90 fits of the benchmark record and the bundled story: it doubled the
                # cost of every full-band fit)
                x = NuisanceFit(0.0, np.maximum(start.log_p, ip - 3.0), np.maximum(start.log_s2, ip - 17.0),
                                x.log_noise, x.phase, x.pair)
                other = self._fit(m, ker, x, tol, fixed_noise=noise is not None)
                fit = other if other.loglike > fit.loglike else fit
            return fit
        except np.linalg.LinAlgError:
            if start is None:
                raise
            return self.fit_nuisance(m, None, tol, noise, retry)  # the warm start did not suit this model

    def _fit(self, m, ker, x0: "NuisanceFit", tol, fixed_noise):
        """Fisher scoring with Levenberg-Marquardt damping in the log parameters, within bounds.

        A quasi-Newton method on the raw gradient stalls here: a component far below the data (a
        mode's excitation at 1e-13 of its line) has a gradient ~ its size in log space, so it sits
        on a plateau, and the Hessian spans ten decades between the line cores and the skirts.
        The Fisher step g / F scales with 1 / size and walks off such plateaus. But far from a
        wrong model's optimum the Fisher information is a poor Hessian and scoring crawls: after
        at most :data:`SCORING_STEPS` steps L-BFGS-B finishes from where scoring got to."""
        nm, nc = len(m.poles), len(x0.log_noise)
        outer = self._outer(m)
        free = np.ones(len(x0.vector()), bool)
        if fixed_noise:
            free[2 * nm:2 * nm + nc] = False
        held = self.held(m, (nm, nc, x0.pair.shape[1]))
        free &= ~held
        x = x0.vector()
        # (a warm start may come from a model that let these ring)
        x = np.where(held, np.where(np.arange(len(x)) < nm, LOG_FLOOR, 0.0), x)
        # no mode may carry more than 100 times the record's largest bin: beyond that S spans more than
        # double precision against the sensor noise and round-off, not data, would drive the fit
        big = np.log(100.0 * np.max(self.trace))
        top_p = big - np.log(np.maximum(ker.ringdown.max(axis=0), 1e-300))
        top_s = big - np.log(np.maximum(ker.driven.max(axis=0), 1e-300))
        lo = np.r_[[LOG_FLOOR] * (2 * nm), [-80.0] * nc, [-50.0] * (2 * nm), [-50.0] * x0.pair.size]
        hi = np.r_[top_p, top_s, [80.0] * nc, [50.0] * (2 * nm), [50.0] * x0.pair.size]
        x = np.clip(x, lo, hi)

        last = {}  # the last trial's S and S^-1: an accepted trial is where the next Fisher step starts

        def value(v):
            try:
                last["x"], last["parts"] = v, self.parts(m, ker, x0.with_vector(v), outer)
                return last["parts"][0]
            except np.linalg.LinAlgError:  # a trial step so extreme that S lost definiteness by round-off
                return -np.inf

        # scoring runs on the powers themselves, not their logs: in logs a component at the floor
        # has gradient and information ~ its size (a plateau no step leaves); linear, both stay finite
        lin = np.zeros(len(x), bool)
        lin[:2 * nm + nc] = True
        zlo, zhi = np.where(lin, np.exp(lo), lo), np.where(lin, np.exp(np.minimum(hi, 700.0)), hi)

        def to_x(z):
            return np.where(lin, np.log(np.maximum(z, 1e-300)), z)

        def scored(x):
            parts = last["parts"] if "x" in last and np.array_equal(last["x"], x) else None
            ll, g, fisher = self.loglike(m, ker, x0.with_vector(x), outer=outer, fisher=True, rows=free,
                                         parts=parts, lazy=True)
            jac = np.where(lin, np.exp(x), 1.0)  # dz/dx
            return ll, g / jac, lambda: fisher() / np.outer(jac, jac)  # (computed only if the fit goes on)

        z = np.where(lin, np.exp(x), x)
        ll, g, fisher = scored(x)
        lam = 1e-3
        for self.iterations in range(1, SCORING_STEPS + 1):
            F = fisher()
            # parameters held at a bound by their gradient, or that the data do not see, stay put
            k = free & ~(((z <= zlo) & (g < 0)) | ((z >= zhi) & (g > 0))) & (np.diag(F) > np.where(lin, 0.0, UNSEEN))
            Fk = F[np.ix_(k, k)]
            d = np.sqrt(np.diag(Fk))
            A = Fk / np.outer(d, d)  # unit diagonal: the damping acts alike on every parameter
            # directions the record does not see (the phase of a coherent fraction at saturation, a
            # mode's phase where its mirror pole is far away: rank-deficient blocks of A) take no
            # step: their Fisher step is round-off over round-off and threw the phases bound to bound
            w, V = np.linalg.eigh(A)
            seen = w > NULL_EIGENVALUE
            gv = (V.T @ (g[k] / d))[seen]
            step = np.zeros_like(z)
            while lam < 1e12:
                step[k] = (V[:, seen] @ (gv / (w[seen] + lam))) / d
                trial = np.clip(z + step, zlo, zhi)
                ll_t = value(to_x(trial))
                if ll_t > ll:
                    break
                lam *= 10.0
            else:
                break
            gain, z = ll_t - ll, trial
            x = to_x(z)
            ll, g, fisher = scored(x)
            lam = max(lam / 10.0, 1e-9)
            if TRACE:
                print(self.iterations, ll, gain, lam, float(step @ g))
            if gain < tol and float(step @ g) < tol:
                return x0.with_vector(x, loglike=ll)
        k = free

        def f(v):
            full = x.copy()
            full[k] = v
            try:
                val, grad = self.loglike(m, ker, x0.with_vector(full), grad=True, outer=outer, rows=k)
            except np.linalg.LinAlgError:
                return 1e300, np.zeros(len(v))
            return -val / scale, -grad[k] / scale

        scale = abs(ll) + 1.0
        # (maxls 8, not 20: where scoring ran out of damping the point is mostly an optimum already,
        # and the first line search failed after 20 trials in 109 of the benchmark record's 200
        # finishes; with 8 those cost 9 and the others end where they did, to 0.003)
        res = minimize(f, x[k], jac=True, method="L-BFGS-B", bounds=list(zip(lo[k], hi[k])),
                       options=dict(maxiter=2000, ftol=tol / scale, gtol=1e-12, maxls=8))
        if -res.fun * scale > ll:
            x = x.copy()
            x[k] = res.x
            ll = -res.fun * scale
        return x0.with_vector(x, loglike=ll)


_ENTRY_INDEX = {}
_PAIR_ENTRIES = ([0, 0, 1, 1, 2, 2, 3, 3], [0, 1, 0, 1, 2, 3, 2, 3])
"""The entries (x, y) of a pair's u u^H, u = (a D_i c_i + b D_j c_j, and its mirror's
conj(a) D'_i conj(c_i) + conj(b) D'_j conj(c_j)), over the coefficients' index 0..3 = (i, j, i',
j'): (i, i), (i, j), (j, i), (j, j), then the mirror's; the index, the kernel table and the
coefficients of :meth:`Whittle._entries` all follow this order."""


@dataclass
class _EntryIndex:
    """The fixed part of :meth:`Whittle._entries` for one shape of model: the paired modes; M's
    entries' rows, columns and kernel-table columns (:func:`_kernel_table`); dM's, each with its
    parameter, sorted by parameter, then column (``order``: that sort of the coefficients as
    :meth:`Whittle._entries` writes them; the C code sums each run of one column into one outer
    product)."""

    members: np.ndarray
    mr: np.ndarray
    mc: np.ndarray
    mk: np.ndarray
    dk: np.ndarray
    dr: np.ndarray
    dc: np.ndarray
    dkk: np.ndarray
    order: np.ndarray


def _entry_index(nm, nc, lo, hi) -> _EntryIndex:
    """:class:`_EntryIndex` for ``nm`` modes, ``nc`` channels and the mode pairs (``lo``, ``hi``)."""
    key = (nm, nc, lo.tobytes(), hi.tobytes())
    if key in _ENTRY_INDEX:
        return _ENTRY_INDEX[key]
    npair = len(lo)
    members = np.ravel(np.column_stack([lo, hi])).astype(int)
    i, n2, ch = np.arange(nm), 2 * nm, 2 * nm + np.arange(nc)
    ring, driven, cross, ccross, rc, crc, one, pair = (0, 2 * nm, 4 * nm, 5 * nm, 6 * nm, 7 * nm, 8 * nm,
                                                       8 * nm + 1)  # the kernel table's columns
    dg, up, dn = np.concatenate([i, nm + i]), (i, nm + i), (nm + i, i)  # c c^H & conj(c) c^T; c c^T; conj(c) c^H
    i2, j2 = np.repeat(lo, 2), np.repeat(hi, 2)
    latent_rows = (i2, j2, nm + i2, nm + j2)  # where each of a latent vector's coefficients sits in V
    pr = np.concatenate([latent_rows[x] for x in _PAIR_ENTRIES[0]])
    pcl = np.concatenate([latent_rows[y] for y in _PAIR_ENTRIES[1]])
    kp = pair + np.arange(16 * npair)
    # M, in the order of Whittle._entries' coefficients
    mr = np.concatenate([dg, dg, up[0], up[0], dn[0], dn[0], ch, pr])
    mc = np.concatenate([dg, dg, up[1], up[1], dn[1], dn[1], ch, pcl])
    mk = np.concatenate([ring + np.arange(2 * nm), driven + np.arange(2 * nm), cross + i, rc + i, ccross + i,
                         crc + i, np.full(nc, one), kp])
    # dM: log p, log s2 (each: the diagonal pair, then c c^T, then conj(c) c^H), log noise, u, v,
    # the members' log p, chi, psi
    k_pair = 4 * nm + nc + np.arange(2 * npair) // 2
    dk = np.concatenate([i, i, i, i, nm + i, nm + i, nm + i, nm + i, ch, n2 + nc + np.tile(i, 2),
                         n2 + nc + nm + np.tile(i, 2), np.tile(members, 8), np.tile(k_pair, 8),
                         np.tile(k_pair + npair, 8)])
    rows4, cols4 = np.concatenate([dg, up[0], dn[0]]), np.concatenate([dg, up[1], dn[1]])
    uv_r, uv_c = np.concatenate([up[0], dn[0]]), np.concatenate([up[1], dn[1]])
    dr = np.concatenate([rows4, rows4, ch, uv_r, uv_r, pr, pr, pr])
    dc = np.concatenate([cols4, cols4, ch, uv_c, uv_c, pcl, pcl, pcl])
    dkk = np.concatenate([ring + np.arange(2 * nm), rc + i, crc + i, driven + np.arange(2 * nm), cross + i,
                          ccross + i, np.full(nc, one), rc + i, crc + i, rc + i, crc + i, kp, kp, kp])
    order = np.lexsort((dc, dk))
    _ENTRY_INDEX[key] = out = _EntryIndex(members, mr, mc, mk, dk[order], dr[order], dc[order], dkk[order], order)
    return out


def _kernel_table(ker, lo, hi) -> np.ndarray:
    """The line shapes M's entries are multiples of, (nb, 8 m + 1 + 16 npairs): ringdown and driven
    kernels of each mode and its mirror, the driven and carried-in cross terms and their conjugates,
    a column of ones (the sensor noise), and for each close pair the products D_x conj(D_y) of the
    amplitudes in its latent vectors (:meth:`Whittle._entries`)."""
    i2, j2 = np.repeat(lo, 2), np.repeat(hi, 2)
    D, Di = ker.amplitude, ker.amplitude_image
    DD = np.stack([D[:, i2], D[:, j2], Di[:, i2], Di[:, j2]])
    X, Y = _PAIR_ENTRIES
    pair = (DD[X] * np.conj(DD[Y])).transpose(1, 0, 2).reshape(len(D), -1)
    return np.hstack([ker.ringdown, ker.ringdown_image, ker.driven, ker.driven_image, ker.cross,
                      np.conj(ker.cross), ker.ringdown_cross, np.conj(ker.ringdown_cross),
                      np.ones((len(D), 1)), pair])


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


def deviance(S, P, nu: float, logdet_p=None):
    """Per-bin deviance 2 nu (tr(S^-1 P) - log det(S^-1 P) - nc) of Welch matrices P against S
    (``logdet_p``: log det P per bin, if known: the record's Welch matrices are scored again and
    again)."""
    nc = S.shape[-1]
    X = np.linalg.solve(S, P)
    tr = np.einsum("bii->b", X).real
    # log det(S^-1 P) = log det P - log det S: an LU of the product itself can hit an exact zero
    # pivot when S spans ten decades (a line on a bin: the error came out infinite)
    logdet = (np.linalg.slogdet(P)[1] if logdet_p is None else logdet_p) - np.linalg.slogdet(S)[1]
    return 2.0 * nu * (tr - logdet - nc)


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
