"""Maximum likelihood on the exact likelihood (:mod:`peterfmu.kalman`): fits, sigmas, score tests,
likelihood ratios and the error a user watches.

What a fit frees
----------------
* the physical parameters asked for (an effect's, or table rows re-estimated);
* the noise levels a record identifies: the white sensor noise of every channel, and white forces
  and torques on those inputs whose effect on the coordinates is not that of another input already
  kept (:func:`identifiable_inputs`: in the 1-DoF pendulum ``tau_x`` drives theta exactly as
  ``F_y`` does and ``tau_y`` eta as ``F_x``, so ``F_x, F_y, F_z, tau_z`` are fitted and ``tau_x,
  tau_y`` held at zero; in the 2-DoF pendulum all six are told apart); with ``--noise red`` or
  ``drift`` also the levels of those readout-noise states.

The common scale of all noise covariances is concentrated out (every level times the same factor
leaves the gains unchanged, so its optimum is closed-form, :meth:`peterfmu.kalman.LogLik.best_scale`):
one sensor level is held as the reference during the search, and the levels are reported with the
scale applied. The optimizer is L-BFGS-B on parameters measured in units of their own standard
error (a diagonal curvature probe at the start sets them), with forward-difference gradients
evaluated in threads (the C loop releases the GIL); a step's candidates are fitted side by side
instead (:meth:`Problem.map`). A sensor level's range starts at
:data:`SENSOR_FLOOR`.

Uncertainties: the observed information (central-difference Hessian of log L in all free
parameters, every noise level included, at the optimum) and the sandwich covariance
H^-1 J H^-1 with J the outer products of the per-sample scores (martingale differences for
innovations, so block sums of them are unbiased).
"""
from __future__ import annotations

import functools
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.optimize import minimize, nnls

from . import kalman
from .effects import resolve, user_rows
from .model import INPUTS, OUTPUTS, assemble
from .parameters import ParameterError, Values


LEVEL_RANGE = 1e3
"""How far a noise level may move from its start, each way, as a factor."""

SENSOR_FLOOR = 1e-6
"""The lowest white sensor noise a fit may reach, as a fraction of the channel's spread per sample."""

MEMO_SIZE = 20_000
"""Evaluations of log L a problem remembers (:meth:`Problem.evaluate`), about 2 MB."""


INVALID = (ParameterError, np.linalg.LinAlgError, FloatingPointError, ValueError, OverflowError)
"""What a model raises where it is not valid (a parameter out of range, a singular filter)."""


def one_blas_thread(fn):
    """``fn`` run with numpy's and scipy's BLAS on one thread (threadpoolctl, where installed): the
    likelihood's own threads (:meth:`Problem._map`) use the cores, and BLAS threads spinning
    between the model's small products took 15 % of them (the 2 h, 25 Hz bench diagnosis 105 s
    instead of 127 s on 2 cores)."""
    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:
            return fn(*args, **kwargs)
        with threadpool_limits(1, "blas"):
            return fn(*args, **kwargs)
    return wrapped


def guarded(fn, bounds):
    """``fn(x)``, or -inf where ``x`` leaves ``bounds`` or the model is not valid there (:data:`INVALID`):
    the log-likelihood as the searches, probes and differences see it."""
    def f(x):
        if any(not (lo <= xi <= hi) for xi, (lo, hi) in zip(x, bounds)):
            return -np.inf
        try:
            return fn(x)
        except INVALID:
            return -np.inf
    return f


def whittle_levels(design, data, iterations: int = 30):
    """Non-negative coefficients c of a spectrum linear in them, S = design @ c, by the Whittle
    likelihood of the averaged periodogram ``data``: minimum of sum (data / S + log S).

    Fisher scoring of that likelihood is a least-squares fit of ``data`` with weights 1 / S^2
    (non-negative, :func:`scipy.optimize.nnls`), repeated with S of the last solution, each step
    halved until the objective falls. The first weights are 1 / data^2 (relative errors), which
    alone miss a line the model misplaces (a relative error is at most 1 where the model is far
    below the data, while the likelihood pays data / S).

    Parameters
    ----------
    design : ndarray (..., k)
        Each coefficient's spectrum in every bin and channel.
    data : ndarray (...)
        The measured spectrum, same units.
    iterations : int
        Most scoring steps.

    Returns
    -------
    ndarray (k,)
    """
    X = design.reshape(-1, design.shape[-1])
    P = np.maximum(data.ravel(), 1e-300)

    def solve(w):
        Aw = X * w[:, None]
        colscale = np.maximum(np.max(np.abs(Aw), axis=0), 1e-300)
        c, _ = nnls(Aw / colscale, P * w, maxiter=50 * X.shape[1])
        return c / colscale

    def objective(c):
        S = X @ c
        return np.inf if not np.all(S > 0) else float(np.sum(P / S + np.log(S)))

    c = solve(1.0 / P)
    best = objective(c)
    for _ in range(iterations):
        S = X @ c
        if not np.all(S > 0):
            break
        new = solve(1.0 / S)
        for _ in range(20):
            v = objective(new)
            if v < best:
                break
            new = 0.5 * (new + c)
        if not v < best - 1e-9 * abs(best):
            break
        c, best = new, v
    return c


class FitError(RuntimeError):
    """A fit that could not be carried out (no valid model near the start, a singular filter)."""


@dataclass(frozen=True)
class NoiseSpec:
    """Which readout-noise states the model carries (their levels are fitted).

    Attributes
    ----------
    red_hz : tuple of float
        Corner frequencies [Hz] of Ornstein-Uhlenbeck readout-noise states, one per channel each
        (several corners a decade apart make a 1/f-like spectrum between them).
    drift : bool
        A random-walk drift per channel (in place of the constant offset).
    offset : bool
        A constant offset per channel (unknown: log L is maximised over it).
    """

    red_hz: tuple = ()
    drift: bool = False
    offset: bool = True

    @classmethod
    def parse(cls, text: str | None, fs: float, duration: float) -> "NoiseSpec":
        """``--noise``: ``white`` (default), ``red`` (OU states at three corners a decade apart from
        ten over the record length up), ``drift``, or both joined by ``+``."""
        words = set((text or "white").replace(",", "+").split("+"))
        allowed = {"white", "red", "drift"}
        bad = words - allowed
        if bad:
            raise ParameterError(f"--noise {text!r}: {', '.join(sorted(bad))} unknown; allowed white, red, drift "
                                 "or red+drift")
        red = ()
        if "red" in words:
            f0 = 10.0 / duration
            red = tuple(f for f in (f0, 10 * f0, 100 * f0) if f < fs / 4)
        return cls(red_hz=red, drift="drift" in words)


def identifiable_inputs(lin, rtol: float = 1e-6, channels=OUTPUTS) -> tuple[str, ...]:
    """The inputs whose white forcing a record can tell apart: greedily, in the order of
    :data:`peterfmu.model.INPUTS`, those whose covariance b b' (b: the input's column of the
    state-space B, restricted to the modes ``channels`` see) is not a combination of the ones kept
    before it. A force that drives only modes no channel sees (F_z without z) is not identified."""
    A, Bs, Cs, _ = lin.state_space()
    Tb = kalman.observable_basis(Cs[[OUTPUTS.index(c) for c in channels]], kalman._eig(A))
    b = Bs if Tb is None else Tb.T @ Bs  # what reaches the modes the channels see
    kept, basis = [], np.zeros((0, b.shape[0] ** 2))
    for i, name in enumerate(INPUTS):
        v = np.outer(b[:, i], b[:, i]).ravel()
        nv = np.linalg.norm(v)
        if nv == 0:
            continue
        v = v / nv
        if len(basis):
            v = v - basis.T @ (basis @ v)
        if np.linalg.norm(v) > rtol:
            kept.append(name)
            basis = np.vstack([basis, v / np.linalg.norm(v)])
    return tuple(kept)


@dataclass
class ExactFit:
    """A model fitted to a record on the exact likelihood.

    Attributes
    ----------
    effects : tuple of str
    parameters : dict
        Every physical value the fit used [its unit] (the fitted ones and those held).
    names : tuple of str
        The fitted physical parameters.
    levels : dict
        Noise levels (ASDs, see :class:`peterfmu.kalman.Noise`), the common scale applied.
    loglike : float
        Maximised log-likelihood.
    n_free : int
        Free parameters (physical and noise).
    evaluations : int
    """

    effects: tuple
    parameters: dict
    names: tuple
    levels: dict
    loglike: float
    n_free: int
    evaluations: int = 0
    converged: bool = True


@dataclass
class Covariance:
    """Uncertainties of a fit (:meth:`Problem.covariance`).

    Attributes
    ----------
    names : tuple of str
        The fitted physical parameters, then ``ln_<level>`` for every noise level.
    values : ndarray
    observed : ndarray (k, k)
        Inverse observed information (NaN rows for parameters held at a bound).
    sandwich : ndarray (k, k) or None
        H^-1 J H^-1.
    held : tuple of str
        Parameters at a bound of their range (no two-sided curvature: no sigma).
    unconstrained : tuple of str
        Parameters the record does not constrain (no curvature, or a sigma wider than the range).
    """

    names: tuple
    values: np.ndarray
    observed: np.ndarray
    sandwich: np.ndarray | None
    held: tuple = ()
    unconstrained: tuple = ()
    flat: dict = field(default_factory=dict)
    """Where the observed information is not definite: the combination of the fitted physical
    parameters along which log L is flattest to first order, {name: change per unit of the first}
    (:meth:`Problem._flat_direction`); empty otherwise."""

    def sigma(self, name, kind="observed"):
        i = self.names.index(name)
        m = self.observed if kind == "observed" else self.sandwich
        return float(np.sqrt(m[i, i])) if m is not None and np.isfinite(m[i, i]) and m[i, i] >= 0 else float("nan")

    def correlation(self, names, kind="observed"):
        idx = [self.names.index(n) for n in names]
        m = (self.observed if kind == "observed" else self.sandwich)[np.ix_(idx, idx)]
        s = np.sqrt(np.abs(np.diag(m)))
        with np.errstate(invalid="ignore", divide="ignore"):
            c = m / np.outer(s, s)
        c = np.clip(c, -1.0, 1.0)
        ok = np.isfinite(np.diag(c))
        c[np.diag_indices_from(c)] = np.where(ok, 1.0, np.nan)
        return c


def describe_flat(flat: dict) -> str:
    """The text of a flat combination (:attr:`Covariance.flat`) for the tables."""
    first = next(iter(flat))
    parts = ", ".join(f"d {n} = {v:.4g}" for n, v in flat.items())
    return (f"log L is flat to first order along {parts} (per unit of {first}): the record constrains "
            f"only combinations across that direction, not these parameters one by one")


def _definite(info) -> bool:
    """Whether a symmetric information matrix is positive definite (a Cholesky factor exists)."""
    try:
        np.linalg.cholesky(0.5 * (info + info.T))
        return bool(np.all(np.isfinite(info)))
    except np.linalg.LinAlgError:
        return False


class Problem:
    """A record and a model family, on the exact likelihood.

    Parameters
    ----------
    measurement : Measurement
        The record (NaN samples are gaps: the filter skips them).
    model : {"single", "double"}
    overrides : dict, optional
        Fixed parameter values (``--set``).
    noise : NoiseSpec, optional
    threads : int, optional
        Threads for the gradient's evaluations (default: the CPUs available, at most 8).
    segment_s : float, optional
        Welch segment length [s] of :attr:`spectra` (default: 8 segments over the longest stretch
        without gaps).
    """

    def __init__(self, measurement, model="single", overrides=None, noise: NoiseSpec | None = None,
                 threads: int | None = None, segment_s: float | None = None):
        self.m = measurement
        self.model = model
        self.overrides = dict(overrides or {})
        self.channels = tuple(measurement.channels)
        self.y = np.ascontiguousarray(measurement.array(), float)
        self.runs = kalman.runs(self.y)
        self.fs = float(measurement.fs)
        self.noise_spec = noise or NoiseSpec()
        lin = assemble(model, self.values(()))
        self.inputs = identifiable_inputs(lin, channels=self.channels)
        self.level_names = self._level_names()
        self.reference = f"sensor_{self.channels[0]}"
        self.threads = threads or max(1, min(len(os.sched_getaffinity(0)), 8))
        self._local = threading.local()
        self._memo = {}
        self.evaluations = 0
        self._spectra = None
        self.segment_s = segment_s
        if segment_s is not None and not (segment_s >= 0 and math.isfinite(segment_s)):
            raise ParameterError(f"--segment {segment_s!r}: allowed a length in seconds >= 0 (0: the default)")

    # -- the model -------------------------------------------------------------------------
    def _level_names(self):
        names = [f"sensor_{c}" for c in self.channels] + [f"force_{i}" for i in self.inputs]
        if self.noise_spec.drift:
            names += [f"drift_{c}" for c in self.channels]
        for k, _ in enumerate(self.noise_spec.red_hz):
            names += [f"red{k}_{c}" for c in self.channels]
        return tuple(names)

    def values(self, effects=(), params=None) -> Values:
        """Parameter values: the overrides, then ``params`` (an effect's parameter set by ``--set`` is
        known to every model, in use only where the effect is)."""
        extra = {r.name: r for e in resolve(effects) for r in e.params}
        given = {**self.overrides, **(params or {})}
        for r in user_rows():
            if r.name in given:
                extra.setdefault(r.name, r)
        return Values(self.model, given, extra=tuple(extra.values()))

    def linear(self, effects=(), params=None):
        return assemble(self.model, self.values(effects, params), resolve(effects))

    def noise(self, levels: dict) -> kalman.Noise:
        """The :class:`peterfmu.kalman.Noise` of the levels (ASDs by name; the held inputs zero)."""
        sensor = [0.0] * 6
        for c in self.channels:
            sensor[OUTPUTS.index(c)] = levels[f"sensor_{c}"]
        force = [levels.get(f"force_{i}", 0.0) for i in INPUTS]
        drift = [0.0] * 6
        if self.noise_spec.drift:
            for c in self.channels:
                drift[OUTPUTS.index(c)] = levels[f"drift_{c}"]
        red = []
        for k, _ in enumerate(self.noise_spec.red_hz):
            r = [0.0] * 6
            for c in self.channels:
                r[OUTPUTS.index(c)] = levels[f"red{k}_{c}"]
            red.append(tuple(r))
        return kalman.Noise(tuple(force), tuple(sensor), self.noise_spec.offset, tuple(drift),
                            tuple(self.noise_spec.red_hz), tuple(red))

    def system(self, effects, params, levels) -> kalman.Discrete:
        return kalman.discretize(self.linear(effects, params), self.noise(levels), self.fs, self.channels)

    def evaluate(self, effects, params, levels, keep=False) -> kalman.LogLik:
        """The log-likelihood at these values (no scale concentrated). A point evaluated before is
        not evaluated again (a fit's start is its score test's centre, its optimum is evaluated
        again for the scale; the filter is deterministic, so the value is the same to the bit)."""
        key = None
        if not keep:
            key = (tuple(effects), tuple(sorted((params or {}).items())), tuple(sorted(levels.items())))
            hit = self._memo.get(key)
            if hit is not None:
                return hit
        self.evaluations += 1
        r = kalman.loglike(self.y, self.system(effects, params, levels), keep=keep, record_runs=self.runs)
        if key is not None:
            if len(self._memo) >= MEMO_SIZE:
                self._memo.clear()
            self._memo[key] = r
        return r

    def profile(self, effects, params, levels) -> tuple[float, float]:
        """(log L with the common noise scale at its optimum, that scale c on the variances)."""
        r = self.evaluate(effects, params, levels)
        c = r.best_scale()
        return r.scaled(c), c

    # -- start values ----------------------------------------------------------------------
    @property
    def spectra(self):
        """Welch cross-spectra of the record (lines, noise starts, the error's bands)."""
        if self._spectra is None:
            from .spectral import cross_spectra
            nper = None
            if self.segment_s:
                nper = int(round(self.segment_s * self.fs))
                nper -= nper % 2
                longest = max(b - a for a, b in self.m.segments)
                if nper < 16 or nper > longest:
                    raise ParameterError(f"--segment {self.segment_s!r} s: allowed {16 / self.fs:g} to "
                                         f"{longest / self.fs:g} s for this record")
            self._spectra = cross_spectra(np.nan_to_num(self.y), self.fs, self.channels, segments=self.m.segments,
                                          nperseg=nper, scale=np.ones(len(self.channels)))
        return self._spectra

    def noise_start(self, effects=(), params=None, every: bool = False):
        """Noise levels from the record's Welch auto-spectra: non-negative least squares of the model's
        sampled spectrum (exact, aliasing included: C (z - A_d)^-1 Q_d,i (z - A_d)^-H C' per input,
        plus the white sensor floor) against the data, bins near the model's lines left out (a
        line's height is its ringing, not the forcing): by relative errors and by the Whittle
        likelihood (:func:`whittle_levels`), whichever start has the higher exact log L, or with
        ``every`` both (a list, one entry where they coincide; no log L evaluated). (The first is close where the model has the
        record's lines; the second where the model misplaces one, which the exact optimum pays for
        with a much larger forcing. Neither always leads to the better optimum.)"""
        sp = self.spectra
        lin = self.linear(effects, params)
        A, B, Cs, _ = lin.state_space()
        T = 1.0 / self.fs
        Ad = kalman.zoh(A, B, T)[0]
        idx = [OUTPUTS.index(c) for c in self.channels]
        C = Cs[idx]
        lam, V = np.linalg.eig(Ad)
        CV = C @ V
        z = np.exp(2j * np.pi * sp.freqs / self.fs)
        data = np.einsum("bii->bi", sp.P).real / (3.0 * sp.nperseg / 8.0)  # per-sample two-sided PSD
        keep = np.ones(len(sp.freqs), bool)
        fmodes = np.abs(np.angle(lam)) * self.fs / (2 * np.pi)
        for f in fmodes:
            keep &= np.abs(sp.freqs - f) > 4 * sp.df
        cols = []
        for name in self.inputs:
            W = np.zeros((6, 6))
            W[INPUTS.index(name), INPUTS.index(name)] = 0.5
            Qi = kalman.process_noise(A, B, W, T)
            Qm = np.linalg.solve(V, np.linalg.solve(V, Qi).conj().T)  # V^-1 Q V^-H
            G = CV[None, :, :] / (z[:, None, None] - lam[None, None, :])   # C V (z - lam)^-1
            cols.append(np.einsum("bcm,mn,bcn->bc", G, Qm, G.conj()).real)
        design, names = [], []
        for name, col in zip(self.inputs, cols):
            design.append(col)
            names.append(f"force_{name}")
        for j, c in enumerate(self.channels):
            col = np.zeros_like(data)
            col[:, j] = self.fs / 2.0  # a one-sided ASD a: variance a^2 fs / 2 per sample, white
            design.append(col)
            names.append(f"sensor_{c}")
        X = np.stack([d[keep] for d in design], axis=-1)
        # relative least squares, then the Whittle likelihood's optimum (the same where it takes no step)
        starts = [self._levels_from(names, whittle_levels(X, data[keep], iterations)) for iterations in (0, 30)]
        if starts[1] == starts[0]:
            starts = starts[:1]
        if every:
            return starts

        def loglike(levels):
            try:
                return self.profile(effects, params, levels)[0]
            except INVALID:
                return -np.inf

        return max(starts, key=loglike)

    def _levels_from(self, names, coef) -> dict:
        """Noise levels (ASDs) from the spectral coefficients of ``names`` (the variances), with the
        floors and the readout-noise states' starts."""
        levels = {}
        for n, cf in zip(names, coef):
            levels[n] = math.sqrt(max(cf, 0.0))
        # a level the spectra cannot see gets a floor well below the others of its kind
        for kind in ("force_", "sensor_"):
            vals = [v for n, v in levels.items() if n.startswith(kind) and v > 0]
            for n in levels:
                if n.startswith(kind) and not levels[n] > 0:
                    levels[n] = 1e-3 * (min(vals) if vals else 1e-12)
        if self.noise_spec.drift:
            for c in self.channels:
                levels[f"drift_{c}"] = 1e-3 * levels[f"sensor_{c}"] * self.fs ** 0.5
        for k in range(len(self.noise_spec.red_hz)):
            for c in self.channels:
                levels[f"red{k}_{c}"] = levels[f"sensor_{c}"]
        return levels

    # -- fitting ---------------------------------------------------------------------------
    def bounds(self, effects, name):
        row = self.values(effects).rows[name]
        lo, hi = row.lower, row.upper
        eps = 1e-12 * max(abs(lo), abs(hi), 1.0)
        return (lo + eps if row.lower_open else lo, hi - eps if row.upper_open else hi)

    @property
    def lines(self):
        """The record's lines (:func:`peterfmu.lines.find_lines` on :attr:`spectra`)."""
        if not hasattr(self, "_lines"):
            from .lines import find_lines
            self._lines = find_lines(self.spectra)
        return self._lines

    def mode_hz(self, effects=(), params=None) -> np.ndarray:
        """The model's mode frequencies as they stand in the record (folded at fs / 2) [Hz]."""
        from .spectral import apparent_hz
        lam = np.linalg.eigvals(self.linear(effects, params).state_space()[0])
        return apparent_hz(lam.imag[lam.imag > 0] / (2 * np.pi), self.fs)

    def line_mismatch(self, effects, params) -> float:
        """How far the record's lines are from the model's modes: the sum of squared distances
        [bins] of each line to the nearest mode, each capped at 3 bins (start values only)."""
        try:
            f = self.mode_hz(effects, params)
        except (ParameterError, np.linalg.LinAlgError, ValueError):
            return np.inf
        df = self.spectra.df
        d = np.array([np.min(np.abs(f - ln.frequency_hz)) / df for ln in self.lines] or [0.0])
        return float(np.sum(np.minimum(d, 3.0) ** 2))

    def search_ranges(self, effects, names, params=None) -> dict:
        """Ranges the start values of ``names`` are sought in: the effects' ``search`` ranges (not for
        readout-only effects: they move no line), 0.7-1.4 times the value for a re-estimate."""
        effs = resolve(effects)
        out = {k: v for e in effs if not e.readout_only for k, v in e.search.items() if k in names}
        v0 = self.values(effects, params).values
        for n in names:
            if not any(n in e.fit_names() for e in effs):
                lo, hi = self.bounds(effects, n)
                out[n] = (max(0.7 * v0[n], lo), min(1.4 * v0[n], hi))
        return out

    def starts(self, effects, names, params=None, limit: int = 2) -> list[dict]:
        """Start values of ``names``: the values in ``params`` (or the defaults), and where the
        parameters move lines, up to ``limit`` points of a grid over :meth:`search_ranges` that bring
        the model's modes closer to the record's lines, each then moved onto them (a simplex on
        :meth:`line_mismatch`, the eigenvalues alone: no likelihood). The Welch lines only find the
        basin; the exact likelihood decides."""
        params = dict(params or {})
        v0 = self.values(effects, params).values
        first = {n: float(params.get(n, v0[n])) for n in names}
        ranges = self.search_ranges(effects, names, params)
        out = [first]
        if not ranges:
            return out
        keys = list(ranges)
        per = {1: 81, 2: 25}.get(len(keys), 7)
        axes = [np.linspace(lo, hi, per) for lo, hi in ranges.values()]
        grid = np.array(np.meshgrid(*axes, indexing="ij")).reshape(len(keys), -1).T
        base = self.line_mismatch(effects, {**params, **first})
        scores = np.array([self.line_mismatch(effects, {**params, **first, **dict(zip(keys, g))}) for g in grid])
        steps = np.array([(hi - lo) / (per - 1) for lo, hi in ranges.values()])
        picked = []
        for i in np.argsort(scores, kind="stable"):
            if not scores[i] < base - 0.5 or len(picked) >= limit:
                break
            if all(np.any(np.abs(grid[i] - grid[j]) > 2.5 * steps) for j in picked):
                picked.append(i)
        bounds = [self.bounds(effects, k) for k in keys]
        for i in picked:
            def f(u, g=grid[i]):
                x = g + u * steps
                if any(not (lo <= xi <= hi) for xi, (lo, hi) in zip(x, bounds)):
                    return 1e30
                v = self.line_mismatch(effects, {**params, **first, **dict(zip(keys, x))})
                return v if np.isfinite(v) else 1e30
            r = minimize(f, np.zeros(len(keys)), method="Nelder-Mead",
                         options={"xatol": 1e-4, "fatol": 1e-6, "maxfev": 200 * len(keys), "initial_simplex":
                                  np.vstack([np.zeros(len(keys)), 0.5 * np.eye(len(keys))])})
            x = grid[i] + (r.x if r.fun <= scores[i] else 0.0) * steps
            out.append({**first, **dict(zip(keys, map(float, x)))})
        return out

    def fit(self, effects=(), names=(), params=None, levels=None, free_noise=True, maxiter=200) -> ExactFit:
        """Maximise log L over the physical parameters ``names`` (from ``params``) and, with
        ``free_noise``, the noise levels (from ``levels``, default :meth:`noise_start` of this model;
        a fit of the noise alone without ``levels`` is made from both of its starts, the better kept).

        In two stages: the physical parameters alone with the noise held, then everything together
        (from a start far from the optimum, the noise levels of a joint search wander off to make up
        for a misplaced line before the line moves)."""
        effects = tuple(effects)
        params = dict(params or {})
        v0 = self.values(effects, params).values
        params = {**params, **{n: float(params.get(n, v0[n])) for n in names}}
        if levels is None and not names and free_noise:  # the noise alone: from both spectral starts
            best = self.fit_best(effects, (), [(params, lv) for lv in self.noise_start(effects, params, every=True)],
                                 True, maxiter)
            if best is None:
                raise FitError("no valid model at the start of the fit of the noise")
            return best
        levels = dict(levels or self.noise_start(effects, params))
        n0 = self.evaluations
        ok = True
        if names:
            params, levels, ll, ok = self._stage(effects, names, params, levels, [], maxiter)
        free_levels = [n for n in self.level_names if n != self.reference] if free_noise else []
        if free_levels or not names:
            params, levels, ll, ok2 = self._stage(effects, names, params, levels, free_levels, maxiter)
            ok = ok and ok2
        try:
            _, c = self.profile(effects, params, levels)
        except INVALID as e:  # (the stages return a point they evaluated; round-off could still refuse it)
            raise FitError(f"no valid model at the end of the fit of {', '.join(names) or 'the noise'}: {e}") from e
        try:
            scaled = {k: v * math.sqrt(c) for k, v in levels.items()}
            ll = self.evaluate(effects, params, scaled).value  # (the levels as returned give this log L)
            levels = scaled
        except INVALID:  # (round-off at the edge of validity: a level driven to its bound; seen once)
            ll = self.evaluate(effects, params, levels).value
        return ExactFit(effects, params, tuple(names), levels, float(ll), len(names) + len(free_levels),
                        self.evaluations - n0, ok)

    def fit_best(self, effects, names, starts, free_noise=True, maxiter=200) -> ExactFit | None:
        """The best of the fits of ``names`` (:meth:`fit`) from each of ``starts``, (params, levels)
        pairs, or None where no start gives a valid model; its ``evaluations`` are those of all."""
        n0 = self.evaluations
        best = None
        for p, lv in starts:
            try:
                f = self.fit(effects, names, p, lv, free_noise, maxiter)
            except FitError:
                continue
            if best is None or f.loglike > best.loglike:
                best = f
        if best is not None:
            best.evaluations = self.evaluations - n0
        return best

    def fit_everything(self, effects, names, params=None) -> ExactFit | None:
        """The fit of ``names`` and the noise from every start, the best (None where none gives a
        valid model): each start of the parameters (:meth:`starts`) with both spectral noise
        starts, and the route of a diagnosis: the noise of the model at its start values fitted
        first, then ``names`` from their starts with that noise held, then everything from those
        levels and from the spectral ones for that model (:meth:`free_noise`). (From the spectral
        starts alone the fit can stay in an optimum far below: on a 20 min, 2 Hz record of the
        hand-written truth with drifts it ended 1.9e4 lower, with the anisotropy's angle on its
        bound.)"""
        effects, names = tuple(effects), tuple(names)
        params = dict(params or {})
        starts = self.starts(effects, names, params)
        direct = [({**params, **st}, lv) for st in starts
                  for lv in self.noise_start(effects, {**params, **st}, every=True)]
        best = self.fit_best(effects, names, direct)
        try:
            null = self.fit(effects, (), params)  # (its parameters are ``params``: it fits none)
        except FitError:
            return best
        held = self.fit_best(effects, names, [({**params, **st}, null.levels) for st in starts], free_noise=False)
        if held is not None:
            routed = self.free_noise(held)
            if best is None or routed.loglike > best.loglike:
                best = routed
        return best

    def free_noise(self, f: ExactFit, spectral: bool = True) -> ExactFit:
        """``f`` fitted again with every noise level free, from its own levels and, with
        ``spectral``, from both of the record's spectral starts for its model
        (:meth:`noise_start`): the best, never below ``f``."""
        starts = [f.levels] + (self.noise_start(f.effects, f.parameters, every=True) if spectral else [])
        g = self.fit_best(f.effects, f.names, [(f.parameters, lv) for lv in starts])
        return g if g is not None and g.loglike > f.loglike else f

    def _stage(self, effects, names, params, levels, free_levels, maxiter):
        keys = list(names) + list(free_levels)
        start = np.array([params[n] for n in names] + [math.log(levels[n]) for n in free_levels])
        bounds = [self.bounds(effects, n) for n in names] + [self.level_bounds(n, u)
                                                             for n, u in zip(free_levels, start[len(names):])]

        def unpack(x):
            p = {**params, **dict(zip(names, x[:len(names)]))}
            lv = dict(levels)
            for n, u in zip(free_levels, x[len(names):]):
                lv[n] = math.exp(u)
            return p, lv

        f = guarded(lambda x: self.profile(effects, *unpack(x))[0], bounds)
        f0 = f(start)
        if not np.isfinite(f0):
            raise FitError(f"no valid model at the start of the fit of {', '.join(keys) or 'the noise'}")
        if keys:
            x, fx, ok = self._maximize(f, start, bounds, f0, maxiter)
        else:
            x, fx, ok = start, f0, True
        p, lv = unpack(x)
        return p, lv, fx, ok

    def level_bounds(self, name, ln_start):
        """Range of a level's logarithm: within LEVEL_RANGE of its start (the spectra's estimate),
        and a sensor level not below :data:`SENSOR_FLOOR` of its channel's spread per sample. A
        model that lacks a line drives some levels to extremes to make up for it (a channel without
        noise, a force without bound), where the innovations' covariance is singular to round-off
        and the likelihood loses its digits (below about 1e-6 of the spread: log L off its exact
        scaling by 2e-9 of its quadratic sum there, 4e-5 at 1e-8)."""
        r = math.log(LEVEL_RANGE)
        lo, hi = ln_start - r, ln_start + r
        if name.startswith("sensor_"):
            lo = max(lo, math.log(self.sensor_floor(name[len("sensor_"):])))
        return (min(lo, ln_start), hi)

    def sensor_floor(self, channel) -> float:
        """The lowest sensor level (one-sided ASD) a fit may reach on ``channel``: :data:`SENSOR_FLOOR`
        of the channel's standard deviation per sample (a white ASD a has variance a^2 fs / 2)."""
        spread = float(self._spreads[self.channels.index(channel)]) or 1.0
        return SENSOR_FLOOR * spread * math.sqrt(2.0 / self.fs)

    @cached_property
    def _spreads(self) -> np.ndarray:
        """Each channel's standard deviation over the record (one pass, at the first fit)."""
        return np.nanstd(self.y, axis=0)

    def full_vector(self, fit: ExactFit):
        """(names, values, bounds) of every parameter the covariance is taken in: the fitted
        physical ones and the natural logarithm of every noise level (the reference's too: no scale
        concentrated)."""
        names = list(fit.names) + [f"ln_{n}" for n in self.level_names]
        x = np.array([fit.parameters[n] for n in fit.names] + [math.log(fit.levels[n]) for n in self.level_names])
        bounds = [self.bounds(fit.effects, n) for n in fit.names] + [(-np.inf, np.inf)] * len(self.level_names)
        return names, x, bounds

    def _values_at(self, fit, x):
        """(parameters, levels) at the point ``x`` of :meth:`full_vector`."""
        k = len(fit.names)
        p = {**fit.parameters, **dict(zip(fit.names, x[:k]))}
        return p, {n: math.exp(u) for n, u in zip(self.level_names, x[k:])}

    def _at(self, fit, x, keep=False):
        return self.evaluate(fit.effects, *self._values_at(fit, x), keep=keep)

    def covariance(self, fit: ExactFit, sandwich: bool = True) -> "Covariance":
        """The observed-information covariance (and the sandwich one) of every free parameter of
        ``fit``, by central differences of log L with steps of half a standard error."""
        names, x, bounds = self.full_vector(fit)

        f = guarded(lambda xx: self._at(fit, xx).value, bounds)
        f0 = f(x)
        h = 0.5 * self._scales(f, x, bounds, f0)
        k = len(x)
        held = np.zeros(k, bool)  # a physical parameter at a bound has no two-sided curvature
        for i in range(len(fit.names)):
            lo, hi = bounds[i]
            if x[i] - h[i] < lo or x[i] + h[i] > hi:
                held[i] = True
        info = -self._hessian_of_values(f, f0, x, h)
        free = ~held & np.isfinite(np.diag(info)) & (np.diag(info) > 0)
        cov = np.full((k, k), np.nan)
        unconstrained = []
        flat = {}
        if free.any():
            sub = info[np.ix_(free, free)]
            if not _definite(sub):  # (name the combination log L is flat along)
                flat = self._flat_direction(fit, x, np.flatnonzero(free), h, names)
            try:
                c = np.linalg.inv(sub)
            except np.linalg.LinAlgError:
                c = np.linalg.pinv(sub)
            cov[np.ix_(free, free)] = c
        sw = None
        if sandwich and free.any():
            sw = np.full((k, k), np.nan)
            idx = np.flatnonzero(free)
            scores = []
            for i in idx:
                r = []
                for s in (+1, -1):
                    xx = x.copy()
                    xx[i] += s * h[i]
                    r.append(xx)
                tp, tm = self._map(lambda xx: self._at(fit, xx, keep=True).terms, r)
                scores.append((tp - tm) / (2 * h[i]))
            g = np.nan_to_num(np.array(scores).T)  # (N, free); no terms before the start is folded in
            block = 64
            nb = len(g) // block
            gb = g[:nb * block].reshape(nb, block, -1).sum(axis=1)
            rest = g[nb * block:].sum(axis=0, keepdims=True)
            J = gb.T @ gb + rest.T @ rest
            Hi = cov[np.ix_(free, free)]
            sw[np.ix_(free, free)] = Hi @ J @ Hi
        for i, n in enumerate(names):
            if i < len(fit.names):
                lo, hi = bounds[i]
                # (a negative variance: the information is not definite there, nothing is known)
                if free[i] and np.isfinite(hi - lo) and not (0.0 <= cov[i, i] <= (hi - lo) ** 2):
                    unconstrained.append(n)
                elif not free[i] and not held[i]:
                    unconstrained.append(n)
        return Covariance(tuple(names), x, cov, sw, tuple(names[i] for i in np.flatnonzero(held)),
                          tuple(unconstrained), flat)

    def _flat_direction(self, fit, x, idx, h, names, samples: int = 200_000) -> dict:
        """The combination of the physical parameters among ``idx`` along which log L is flattest
        to first order at ``x``, {name: change per unit change of the first name}, or {}.

        The first-order information sum_k dv_k' F^-1 dv_k + 1/2 tr(F^-1 dF F^-1 dF) (Harvey's
        form; v the innovations with the offsets at their estimate, F the steady one, derivatives
        by central differences with steps ``h``) over the samples after the start is folded in, at
        most ``samples`` of them (every m-th): positive semi-definite by construction and free of
        second differences of log L, so its smallest eigenvector is the flat combination to the
        innovations' precision where the observed information, differenced along the parameters'
        own axes, has lost it in round-off (a common rotation of the apparatus and the readout
        about z: log L falls along it only at second order in the angle). Components below 1e-3
        of the largest (in units of ``h``) are left out."""
        N = len(self.y)
        rows = None

        def run(xx):
            sys = self.system(fit.effects, *self._values_at(fit, xx))
            first = kalman.loglike(self.y, sys, record_runs=self.runs)
            off = sys.D[:, sys.d1:] @ first.offsets if sys.D.shape[1] > sys.d1 else 0.0
            r = kalman.loglike(self.y - off, kalman.without_offsets(sys), keep=True)
            F = sys.C @ kalman.riccati(sys.A, sys.Q, sys.C, sys.R) @ sys.C.T + np.diag(sys.R)
            return r.innovations[rows] * np.sqrt(np.diag(F)), F

        phys = [c for c, i in enumerate(idx) if i < len(fit.names)]
        if len(phys) < 2:
            return {}
        try:
            rows = np.arange(min(N - 1, 200), N, max(1, (N - 200) // samples))  # (the fold: ~d samples in)
            v0, F0 = run(x)
            pts = []
            for i in idx:
                for sgn in (1.0, -1.0):
                    xx = x.copy()
                    xx[i] += sgn * h[i]
                    pts.append(xx)
            rest = self._map(run, pts)
            ok = np.all(np.isfinite(v0), axis=1)
            for v, _ in rest:
                ok &= np.all(np.isfinite(v), axis=1)
            m = N / max(len(rows), 1)
            L0 = np.linalg.cholesky(F0)
            Fi = np.linalg.inv(F0)
            J = np.stack([np.linalg.solve(L0, (rest[2 * c][0][ok] - rest[2 * c + 1][0][ok]).T).T / 2.0
                          for c in range(len(idx))], axis=2)  # per unit of h
            dF = [(rest[2 * c][1] - rest[2 * c + 1][1]) / 2.0 for c in range(len(idx))]
            G = np.einsum("npi,npj->ij", J, J) * m
            G += np.array([[0.5 * ok.sum() * m * np.trace(Fi @ a @ Fi @ b) for b in dF] for a in dF])
            if not np.all(np.isfinite(G)):
                return {}
            u = np.linalg.eigh(0.5 * (G + G.T))[1][:, 0]
        except INVALID:
            return {}
        u = u / np.max(np.abs(u))
        keep = [c for c in phys if abs(u[c]) >= 1e-3]
        if len(keep) < 2:
            return {}
        d = {names[idx[c]]: float(u[c] * h[idx[c]]) for c in keep}  # (in the parameters' units)
        first = d[names[idx[keep[0]]]]
        return {n: v / first for n, v in d.items()}

    def _hessian_of_values(self, f, f0, x, h):
        """log L's Hessian by central differences of its values: 2 k^2 evaluations."""
        k = len(x)
        pts, index = [], []
        for i in range(k):
            for s in (+1, -1):
                xx = x.copy()
                xx[i] += s * h[i]
                pts.append(xx)
                index.append((i, i, s, s))
        for i in range(k):
            for j in range(i + 1, k):
                for si, sj in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                    xx = x.copy()
                    xx[i] += si * h[i]
                    xx[j] += sj * h[j]
                    pts.append(xx)
                    index.append((i, j, si, sj))
        vals = self._map(f, pts)
        H = np.zeros((k, k))
        diag = {}
        for (i, j, si, sj), v in zip(index, vals):
            if i == j:
                diag[(i, si)] = v
        for i in range(k):
            H[i, i] = (diag[(i, 1)] + diag[(i, -1)] - 2 * f0) / h[i] ** 2
        # cross terms: the mean of the one-quadrant estimates s_i s_j (f(s_i, s_j) - f(s_i, 0) - f(0, s_j)
        # + f0) / (h_i h_j) that are valid (a probe beyond the model's validity drops its quadrant)
        quads = {}
        for (i, j, si, sj), v in zip(index, vals):
            if i != j:
                with np.errstate(invalid="ignore"):  # (-inf - -inf beyond a bound: dropped below)
                    q = si * sj * (v - diag[(i, si)] - diag[(j, sj)] + f0) / (h[i] * h[j])
                if np.isfinite(q):
                    quads.setdefault((i, j), []).append(q)
        for i in range(k):
            for j in range(i + 1, k):
                H[i, j] = H[j, i] = float(np.mean(quads[(i, j)])) if (i, j) in quads else np.nan
        return H

    def _map(self, f, points):
        """``[f(p) for p in points]``, in :attr:`threads` threads (serially inside :meth:`map`)."""
        if self.threads > 1 and len(points) > 1 and not getattr(self._local, "inside", False):
            with ThreadPoolExecutor(self.threads) as ex:
                return list(ex.map(f, points))
        return [f(x) for x in points]

    def map(self, f, items) -> list:
        """``[f(i) for i in items]`` with the items spread over :attr:`threads` threads, each ``f``
        evaluating serially: many small fits (a step's candidates, most of one to three
        parameters) share the cores better so than each spreading its few differences, and give
        the same results as one after the other."""
        items = list(items)
        if self.threads < 2 or len(items) < 2 or getattr(self._local, "inside", False):
            return [f(i) for i in items]

        def one(i):
            self._local.inside = True
            try:
                return f(i)
            finally:
                self._local.inside = False

        with ThreadPoolExecutor(min(self.threads, len(items))) as ex:
            return list(ex.map(one, items))

    def _scales(self, f, x, bounds, f0):
        """Each parameter's standard error from a probe of the curvature along its axis, the
        optimizer's units: the step is grown or shrunk until it moves log L by 0.1 to 10 units.
        At a bound (a loss of zero) the probe is one-sided: x + h and x + 2h."""
        h = np.where(np.abs(x) > 0, 1e-4 * np.abs(x), 1e-6)
        h = np.array([min(0.1 * (hi - lo), hh) if np.isfinite(hi - lo) else hh for hh, (lo, hi) in zip(h, bounds)])
        out = np.full(len(x), np.nan)
        todo = np.ones(len(x), bool)

        def offsets(i):
            lo, hi = bounds[i]
            if x[i] - h[i] >= lo and x[i] + h[i] <= hi:
                return (-1.0, 1.0)
            return (1.0, 2.0) if x[i] + 2 * h[i] <= hi else (-2.0, -1.0)

        for _ in range(8):
            idx = np.flatnonzero(todo)
            steps = [offsets(i) for i in idx]
            pts = []
            for i, st in zip(idx, steps):
                for s_ in st:
                    xx = x.copy()
                    xx[i] += s_ * h[i]
                    pts.append(xx)
            vals = np.array(self._map(f, pts)).reshape(len(idx), 2)
            for i, (a, b), st in zip(idx, vals, steps):
                if not np.isfinite([a, b]).all():  # a probe beyond the model's validity: shrink it
                    h[i] /= 10.0
                    continue
                move = np.nanmax(np.abs(np.array([a, b]) - f0)) if np.isfinite([a, b]).all() else np.inf
                if st == (-1.0, 1.0):
                    curv = -(a + b - 2 * f0) / h[i] ** 2
                else:  # f0, f(1h), f(2h) (or f(-2h), f(-1h), f0): the second difference
                    curv = -(b - 2 * a + f0) / h[i] ** 2 if st == (1.0, 2.0) else -(f0 - 2 * b + a) / h[i] ** 2
                if 0.1 <= move <= 10 and np.isfinite(curv) and curv > 0:
                    out[i], todo[i] = 1.0 / math.sqrt(curv), False
                elif move > 10 or not np.isfinite(move):
                    h[i] /= 10.0
                else:
                    h[i] *= 10.0
            if not todo.any():
                break
        return np.where(np.isfinite(out), out, h)

    def _maximize(self, f, x0, bounds, f0, maxiter):
        """Maximise ``f`` from ``x0`` by L-BFGS-B in units of each parameter's standard error at the
        start. Returns (x, f(x), converged)."""
        scale = self._scales(f, x0, bounds, f0)
        ub = [((lo - x) / s if np.isfinite(lo) else None, (hi - x) / s if np.isfinite(hi) else None)
              for x, s, (lo, hi) in zip(x0, scale, bounds)]
        h = 1e-3
        best = {"u": np.zeros(len(x0)), "f": f0}
        lo_b = np.array([lo for lo, _ in bounds], float)
        hi_b = np.array([hi for _, hi in bounds], float)

        def at(u):  # (a point the optimizer puts on a bound stays on it: x0 + u s rounds past it)
            return np.clip(x0 + u * scale, lo_b, hi_b)

        def fg(u):  # log L and its forward-difference gradient (steps of 1e-3 standard errors)
            x = at(u)
            pts = [x]
            for i in range(len(x)):
                uu = u.copy()
                uu[i] += h
                pts.append(x0 + uu * scale)
            vals = np.array(self._map(f, pts))
            fx = vals[0]
            if not np.isfinite(fx):
                return 1e300, np.zeros(len(u))
            if fx > best["f"]:
                best.update(u=u.copy(), f=fx)
            with np.errstate(invalid="ignore"):
                g = (vals[1:] - fx) / h
            if not np.all(np.isfinite(g)):  # a step beyond a bound: the backward difference there
                for i in np.flatnonzero(~np.isfinite(g)):
                    uu = u.copy()
                    uu[i] -= h
                    g[i] = (fx - f(at(uu))) / h
            g = np.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0)
            return -fx, -g

        res = minimize(fg, np.zeros(len(x0)), jac=True, method="L-BFGS-B", bounds=ub,
                       options={"maxiter": maxiter, "ftol": 1e-10, "gtol": 1e-2, "maxls": 30})
        return at(best["u"]), best["f"], bool(res.success)
