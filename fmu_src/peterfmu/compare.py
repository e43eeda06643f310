"""Model vs measurement (issue #5): fit, score and explain where a model fails.

The **error** of a model on a record is its Whittle deviance summed over all bins of the record's
Welch spectra, divided by the deviance a correct model is expected to have (complex Wishart,
:func:`~peterfmu.likelihood.expected_deviance`):

    error = sum_b 2 nu [tr(S_b^-1 P_b) - log det(S_b^-1 P_b) - nc] / (nb E[d]),

so it is >= 0, about 1 when the model explains the record down to its noise and grows with every
line the model misses, misplaces or puts in the wrong channels. It is comparable between models on
the same record (same bins, same normalisation). Model selection uses the likelihood itself (see
:mod:`peterfmu.diagnose`).
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from . import fastlik
from .effects import CATALOGUE, resolve
from .likelihood import Whittle, active_bins, deviance, expected_deviance, modal, mode_frequencies
from .lines import find_lines, local_continuum, peak_shape
from .model import OUTPUTS, assemble
from .parameters import ParameterError, Values, table
from .spectral import cross_spectra

REESTIMATES = {
    "single": ("kappa_t", "kappa_b", "l0", "l1", "l_c", "I33", "m"),
    "double": ("kappa_t", "kappa_b", "l0", "l1", "l_c", "I33", "m", "a_kappa_t", "a_l0", "a_m"),
}
"""Nominal parameters offered as re-estimate candidates (each named by the parameter itself)."""
EXACTLY_DEGENERATE = (("kappa_t", "I33"), ("kappa_b", "m"))
"""Re-estimates one record cannot tell apart at all (the torsion line is sqrt(kappa_t / I33), the
bounce sqrt(kappa_b / m)), the usual suspect first: a fibre constant is known to a few per cent at
best (the seed paper's own kappa_b is off), a mass and a moment of inertia come from a balance and
a drawing. Where their fits tie, the diagnosis names the first (:func:`peterfmu.diagnose.prefer`)."""
REESTIMATE_DEGENERACY = {
    "kappa_t": "the torsion line fixes kappa_t / I33 only (an added torsional stiffness, e.g. electrostatic, "
               "is the same as a larger kappa_t in one run)",
    "I33": "the torsion line fixes kappa_t / I33 only",
    "kappa_b": "the bounce line fixes kappa_b / m only",
    "m": "the bounce line fixes kappa_b / m; the swing hardly depends on m",
    "l0": "the swing fixes mostly l0 + l1",
    "l1": "the swing fixes mostly l0 + l1",
    "l_c": "only the ratio of the translations to the swing angles shows l_c",
}
CORE_HALO = 12
"""Half-width [bins] of the line cores the parameter searches run on."""
BANDS_HZ = (0.0, 0.01, 0.1, 1.0, 3.0, np.inf)
"""Band edges of the error breakdown [Hz]."""


@dataclass
class Candidate:
    """Something that may be missing from a model: an effect, or a re-estimate of a parameter.

    Attributes
    ----------
    name : str
        Effect name or parameter name.
    effects : tuple of str
        Effects it adds to the model.
    fit : tuple of str
        Parameters it frees.
    explanation, degeneracy : str
        What it is physically; what it cannot be told apart from.
    """

    name: str
    effects: tuple
    fit: tuple
    explanation: str = ""
    degeneracy: str = ""


def candidates(model: str = "single") -> list[Candidate]:
    """The catalogue's effects (including user effects loaded so far) and the re-estimates."""
    out = []
    for name, cls in CATALOGUE.items():
        e = cls()
        out.append(Candidate(name, (name,), e.fit_names(), e.explanation, e.degeneracy))
    rows = {p.name: p for p in table(model)}
    for name in REESTIMATES[model]:
        out.append(Candidate(name, (), (name,), f"re-estimate of {name} ({rows[name].description})",
                             REESTIMATE_DEGENERACY.get(name, "")))
    return out


def candidate(name: str, model: str = "single") -> Candidate:
    """One candidate by name (an effect or a parameter)."""
    found = {c.name: c for c in candidates(model)}
    if name not in found:
        raise ParameterError(f"candidate {name!r} is unknown for the {model} model: allowed " + ", ".join(found))
    return found[name]


@dataclass
class Fit:
    """A model fitted to a record: which effects, the fitted parameters, the likelihood."""

    effects: tuple
    parameters: dict
    loglike: float
    nuisance: object = None
    n_fitted: int = 0


MAX_SEGMENT_S = 1800.0
"""Longest Welch segment [s] by default (or :data:`SEGMENT_PERIODS` of the model's slowest mode, if
longer): see :func:`welch_segment`."""
SEGMENT_PERIODS = 4.0


def slowest_mode_hz(lin) -> float:
    """Frequency [Hz] of the slowest oscillating mode of the linear model ``lin``."""
    lam = np.linalg.eigvals(lin.state_space()[0])
    return float(np.min(lam.imag[lam.imag > 0])) / (2 * np.pi)


def welch_segment(measurement, slowest_hz: float, segment_s: float | None = None) -> int:
    """Welch segment length [samples] for ``measurement``.

    By default the longest stretch cut into 8 half-overlapping segments, but no segment longer than
    max(:data:`MAX_SEGMENT_S`, :data:`SEGMENT_PERIODS` / ``slowest_hz``): the number of bins the
    likelihood must visit grows with the segment (a driven line's skirt spans a fixed band in Hz),
    so a day-long record would cost 12 times a 2 h one at full resolution, while more segments make
    the Welch matrices better estimates. The price is frequency resolution: splittings below a few
    bins of 1 / segment go unseen (``inertia_asymmetry`` needs ~3 h segments), so pass ``segment_s``
    to choose: seconds, or 0 for the finest the record allows (8 segments).

    Parameters
    ----------
    measurement : Measurement
    slowest_hz : float
        The model's slowest mode [Hz].
    segment_s : float, optional
        Segment length [s]; 0 for 8 segments of the longest stretch; None for the default.
    """
    from .measurement import DataError
    from .spectral import segment_length
    longest = max(b - a for a, b in measurement.segments)
    full = segment_length(longest)
    if segment_s is None:
        cap = max(MAX_SEGMENT_S, SEGMENT_PERIODS / slowest_hz) * measurement.fs
        return min(full, int(cap) - int(cap) % 2)
    if not np.isfinite(segment_s) or segment_s < 0:
        raise DataError(f"segment {segment_s!r} s: allowed 0 (the finest the record allows) or a length in "
                        f"seconds up to the longest stretch, {longest / measurement.fs:g} s")
    if segment_s == 0:
        return full
    L = int(round(segment_s * measurement.fs))
    L -= L % 2
    if L > longest or L < 16:
        raise DataError(f"segment {segment_s:g} s is {L} samples at {measurement.fs:g} Hz: allowed 16 samples "
                        f"({16 / measurement.fs:g} s) up to the longest stretch, {longest / measurement.fs:g} s "
                        "(or 0 for the finest the record allows)")
    return L


SEARCH = "gradient"
"""How multi-parameter candidates are searched: "gradient" (L-BFGS-B, envelope gradients) or
"nelder-mead"."""


class Problem:
    """A record and a model family: everything needed to fit and score variants of the model.

    Parameters
    ----------
    measurement : Measurement
        The record.
    model : {"single", "double"}
    overrides : dict
        Fixed parameter values (``--set``, ``paper_eq1``).
    segment_s : float, optional
        Welch segment length [s] (see :func:`welch_segment`).
    """

    def __init__(self, measurement, model="single", overrides=None, segment_s=None):
        self.m = measurement
        self.model = model
        self.overrides = dict(overrides or {})
        self.channels = tuple(measurement.channels)
        self.index = [OUTPUTS.index(c) for c in self.channels]
        nperseg = welch_segment(measurement, slowest_mode_hz(self.linear(())), segment_s)
        self.spectra = cross_spectra(measurement.array(), measurement.fs, self.channels,
                                     segments=measurement.segments, nperseg=nperseg)
        self.lines = find_lines(self.spectra)
        base = self.modal(())
        self.active = active_bins(self.spectra, base.freqs_hz)
        self.whittle = Whittle(self.spectra, self.active)
        self.floor = self.whittle.floor
        # the searches run on the line cores only, with the sensor noise held
        core = np.zeros(len(self.spectra.freqs), bool)
        for f in [ln.frequency_hz for ln in self.lines] + list(base.freqs_hz):
            k = int(round(f / self.spectra.df)) - self.spectra.first_bin
            core[max(k - CORE_HALO, 0):max(k + CORE_HALO + 1, 0)] = True
        self.core = Whittle(self.spectra, core)
        self.noise = np.log(self.floor / self.spectra.window_power)
        nf = self.whittle.fit_nuisance(base, start=self.core.fit_nuisance(base, noise=self.noise, tol=1e-2),
                                       retry=False)
        self._start = nf
        self.noise = nf.log_noise
        self._core_profiles = {}  # (effects, parameters) -> cold line-core nuisance fit (see profile)
        self.logdet_p = np.linalg.slogdet(self.spectra.P)[1]  # (every comparison's deviance needs it)
        self._evaluated = []  # (fit, comparison) of the last evaluations
        self.all_bins = fastlik.Arrays(P=(self.spectra.P, complex))  # every bin's, for the native scores

    # -- models -------------------------------------------------------------------------------
    def values(self, effects, params=None) -> Values:
        extra = tuple(r for e in resolve(effects) for r in e.params)
        return Values(self.model, {**self.overrides, **(params or {})}, extra=extra)

    def linear(self, effects, params=None):
        return assemble(self.model, self.values(effects, params), resolve(effects))

    def modal(self, effects, params=None):
        return modal(self.linear(effects, params), self.spectra, self.index)

    def profile(self, effects, params=None, start=None, core=False):
        """Log-likelihood maximised over the nuisance, and the nuisance fit (``core``: on the line
        cores with the sensor noise held, for searches)."""
        if core:  # cold starts: the nuisance has local optima, a warm start would make the search path-dependent
            # so the result depends on the model alone, and the searches ask for the same point again
            # (a start ranked in _starts, then the first point of its search; the point a search chose)
            key = (tuple(e.name for e in resolve(effects)), tuple(sorted((params or {}).items())))
            if key not in self._core_profiles:
                self._core_profiles[key] = self.core.fit_nuisance(self.modal(effects, params), start=None,
                                                                  noise=self.noise, tol=1e-2)
            nf = self._core_profiles[key]
        else:
            md = self.modal(effects, params)
            # the full fit from this model's own line-core fit: the full nuisance problem has local
            # optima a cold start falls into
            own = start is None
            start = start if start is not None else self.profile(effects, params, core=True)[1]
            nf = self.whittle.fit_nuisance(md, start=start, retry=not own)
        return nf.loglike, nf

    @contextmanager
    def frozen(self, fit: Fit):
        """Within this block the full likelihood keeps ``fit``'s decision of which modes start every
        segment stationary (:meth:`peterfmu.likelihood.Whittle.stationary`): it depends on how fast
        a mode decays, so the profile steps at the loss where a mode starts to forget its start
        (0.0017 for the swing in 1600 s segments), and curvature steps across it left a loss of
        0.0027 (sigma 0.00037) without a standard error."""
        self.whittle.frozen = self.whittle.stationary(self.modal(fit.effects, fit.parameters))
        try:
            yield
        finally:
            self.whittle.frozen = None

    def bounds(self, effects, name):
        rows = dict(self.values(effects).rows)
        p = rows[name]
        span = p.upper - p.lower
        eps = 1e-9 * span if p.lower_open or p.upper_open else 0.0
        return p.lower + eps, p.upper - eps

    # -- fitting ------------------------------------------------------------------------------
    def line_mismatch(self, effects, params) -> float:
        """Cheap pre-score: squared distance [bins, capped at 3] of each data line to the nearest mode."""
        try:
            f = mode_frequencies(self.linear(effects, params), self.spectra)
        except (ParameterError, np.linalg.LinAlgError):
            return np.inf
        d = np.array([np.min(np.abs(f - ln.frequency_hz)) / self.spectra.df for ln in self.lines] or [0.0])
        return float(np.sum(np.minimum(d, 3.0) ** 2))

    def _ranges(self, effects, names, base_params):
        """Search ranges of the parameters ``names``: the effects' ``search`` ranges, +-30 % for a
        re-estimate of a nominal parameter."""
        effs = resolve(effects)
        search = {k: v for e in effs for k, v in e.search.items() if k in names}
        v0 = self.values(effects, base_params).values
        for n in names:
            if not any(n in e.fit_names() for e in effs):  # a re-estimate of a nominal parameter
                search[n] = (v0[n] * 0.7, v0[n] * 1.4)
        return search

    def _starts(self, effects, names, base_params, limit=2, near=None):
        """Starting points: a grid over the searched parameters (:meth:`_ranges`) ranked by
        :meth:`line_mismatch`, the defaults for the rest. ``near``: values of ``names`` found
        before (the candidate's fit alone): the first start, and grid points the line positions
        cannot choose among are not ranked by the likelihood (that ranking chose ``near``)."""
        effs = resolve(effects)
        search = self._ranges(effects, names, base_params)
        v0 = self.values(effects, base_params).values
        if not search:
            return [{**base_params, **(near or {})}]
        readout = all(e.readout_only for e in effs) and effs
        n_axis = {1: 121, 2: 13}.get(len(search), 7) if not readout else {1: 9, 2: 5}.get(len(search), 3)
        axes = {k: np.unique(np.r_[np.linspace(lo, hi, n_axis), v0[k]]) for k, (lo, hi) in search.items()}
        grid = np.meshgrid(*axes.values(), indexing="ij")
        pts = [dict(zip(axes, vals)) for vals in zip(*(g.ravel() for g in grid))]
        if readout:  # the line positions do not move: every grid point is a tie for them
            pts = pts[:: max(1, len(pts) // 27)]
        x_def = np.array([v0[k] for k in search])
        span = np.array([hi - lo for lo, hi in search.values()])
        # ties (a grid the line positions do not care about) go to the point nearest the defaults
        scored = sorted(((self.line_mismatch(effects, {**base_params, **p}),
                          float(np.sum(((np.array(list(p.values())) - x_def) / span) ** 2)), i)
                         for i, p in enumerate(pts)))
        good = [i for sc, _, i in scored if np.isfinite(sc) and sc <= scored[0][0] + 0.5]
        if len(good) > 1 and near is None:
            # the line positions cannot choose among these (e.g. a direction): the likelihood does
            def lik(i):
                try:
                    return -self.profile(effects, {**base_params, **pts[i]}, core=True)[0]
                except (ParameterError, np.linalg.LinAlgError):
                    return np.inf

            if len(search) == 1:
                ranked = self._rank_line(sorted(good), lik)  # (the 1-D grid's points are in order)
            else:
                pick = [good[j] for j in np.unique(np.linspace(0, len(good) - 1, min(len(good), 60)).astype(int))]
                ranked = {i: lik(i) for i in pick}
            done = sorted((v, i) for i, v in ranked.items() if np.isfinite(v))
            order = [i for _, i in done] + [i for i in good if i not in ranked]
        else:
            order = [i for sc, _, i in scored if np.isfinite(sc)]

        def apart(p, others, gap):  # p differs from each of others by more than gap[k] in some k
            return all(any(abs(p[k] - q[k]) > gap[k] for k in search) for q in others)

        out = [] if near is None else [{**base_params, **near}]
        spread = {k: (hi - lo) / 6 for k, (lo, hi) in search.items()}
        for i in order:
            p = {**base_params, **pts[i]}
            if apart(p, out, spread):
                out.append(p)
            if len(out) >= limit:
                break
        if not readout:  # (``near`` is an optimum already)
            first = 0 if near is None else 1
            out = out[:first] + [self._match_lines(effects, p, search) for p in out[first:]]
            # grid points apart may move onto the same line positions (a misalignment's two starts
            # came out 3e-4 grid steps apart): a second search from there repeats the first
            # (280 cold fits, to the same optimum); distinct: 0.01 grid steps apart
            same = {k: 0.01 * ((hi - lo) / 120) for k, (lo, hi) in search.items()}
            kept = []
            for p in out:
                if apart(p, kept, same):
                    kept.append(p)
            out = kept
        return out or [dict(base_params)]

    @staticmethod
    def _rank_line(line, lik, coarse: int = 13):
        """``lik`` (lower is better) at points of ``line`` (grid indices in order along one
        parameter): at ``coarse`` of them evenly spaced, then halving the gaps either side of the
        best so far down to neighbours (about 20 evaluations where 60 evenly spaced were ranked:
        the profile along one parameter the line positions do not see is smooth). Returns
        {index: value} of those evaluated."""
        js = sorted(set(np.linspace(0, len(line) - 1, min(coarse, len(line))).astype(int)))
        vals = {j: lik(line[j]) for j in js}
        while True:
            done = sorted(vals)
            best = min(done, key=lambda j: vals[j])
            k = done.index(best)
            mids = [(a + b) // 2 for a, b in ((done[k - 1] if k else best, best),
                                               (best, done[k + 1] if k + 1 < len(done) else best)) if b - a > 1]
            if not mids:
                return {line[j]: v for j, v in vals.items()}
            for j in mids:
                vals[j] = lik(line[j])

    def _match_lines(self, effects, p, search):
        """``p`` moved (Nelder-Mead on :meth:`line_mismatch`, no likelihood) until the modes sit on
        the data's lines: the grid is a fraction of a bin too coarse for a resolved line, and the
        profile likelihood of a misplaced line has local optima (the nuisance absorbs part of the
        offset) that a search started a few tenths of a bin away can stall in."""
        keys = list(search)
        x0 = np.array([p[k] for k in keys])
        scale = np.array([(hi - lo) / 120 for lo, hi in search.values()])
        bounds = [self.bounds(effects, k) for k in keys]

        def f(u):
            x = x0 + u * scale
            if any(not (lo <= xi <= hi) for xi, (lo, hi) in zip(x, bounds)):
                return np.inf
            return self.line_mismatch(effects, {**p, **dict(zip(keys, x))})

        f0 = f(np.zeros(len(keys)))
        u, fun = nelder_mead(f, len(keys), (1.0, 0.1), xatol=1e-3, fatol=1e-5, maxfev=100 * len(keys))
        return {**p, **dict(zip(keys, x0 + u * scale))} if fun < f0 else p

    def fit(self, effects, names, fixed=None, limit=2, near=None) -> Fit:
        """Maximise the profile likelihood over the parameters ``names`` with ``effects`` in the model
        (``fixed``: values of earlier fits kept; ``near``: values of ``names`` found before, the
        first start, see :meth:`_starts`)."""
        effects = tuple(effects)
        fixed = dict(fixed or {})
        if not names:
            ll, nf = self.profile(effects, fixed)
            return Fit(effects, fixed, ll, nf, 0)
        bounds = [self.bounds(effects, n) for n in names]
        v0 = self.values(effects, fixed).values
        scale = np.array([_step(n, v0[n], b) for n, b in zip(names, bounds)])
        searched = {k: v for e in resolve(effects) for k, v in e.search.items()}
        if len(names) == 1 and not any(names[0] in e.fit_names() for e in resolve(effects)):
            scale = np.array([0.7 * abs(v0[names[0]]) / 120])  # one step of the re-estimate grid
        elif len(names) == 1 and names[0] in searched:
            lo, hi = searched[names[0]]
            scale = np.array([(hi - lo) / 120])
        best = None
        starts = self._starts(effects, names, fixed, limit, near)
        rematched = False
        for start in starts:  # (the list may grow by one: see the end of the loop)
            x0 = np.array([start.get(n, v0[n]) for n in names])
            warm = {"x": None}

            def f(u):
                x = x0 + u * scale
                if any(not (lo <= xi <= hi) for xi, (lo, hi) in zip(x, bounds)):
                    return 1e300
                try:
                    ll, nf = self.profile(effects, {**fixed, **dict(zip(names, x))}, core=True)
                except (ParameterError, np.linalg.LinAlgError):
                    return 1e300
                warm["x"] = nf
                return -ll

            if len(names) == 1:  # a bracket of one grid step either side, Brent's method
                u, fun = brent(lambda u: f(np.atleast_1d(u)), xatol=1e-4, fatol=BRENT_FATOL)
                u = np.atleast_1d(u)
                f(u)  # leave the warm start at the chosen point (cached)
            elif SEARCH == "nelder-mead":
                u, fun = nelder_mead(f, len(names), (1.0, 0.2), xatol=1e-3, fatol=0.05,
                                     maxfev=60 * len(names) + 20)
                f(u)  # leave the warm start at the chosen point
            else:
                # (no simplex after a search from ``near`` that made no progress: an optimum already)
                u, fun = self._gradient_search(effects, names, fixed, x0, scale, bounds, f, warm,
                                               fallback=near is None or start is not starts[0])
            if warm["x"] is not None and (best is None or fun < best[0]):
                best = (fun, dict(zip(names, x0 + u * scale)), warm["x"])
            if start is starts[-1] and best is not None and not rematched:
                # the search may leave the data's lines: an undamped line is the window's kernel,
                # whose leakage vanishes beyond one bin when the pole sits on a bin, so the profile of
                # a line a bin or more off the data's has holes (thousands of units deep, ~0.1 bin
                # wide) where the model's line crosses a bin, and a search stops at their edge (an
                # anisotropy at 0.0468 for 0.05 while the direction was still wrong). Once more from
                # the result moved back onto the lines, the other parameters kept (those the line
                # positions do not care about, which the simplex on them let wander, go back).
                rematched = True
                ranges = self._ranges(effects, names, fixed)
                at = {**fixed, **best[1]}
                if ranges and self.line_mismatch(effects, at) > 0.1 + min(
                        self.line_mismatch(effects, {**fixed, **s}) for s in starts):
                    q = self._match_lines(effects, at, ranges)
                    for k in ranges:
                        back = {**q, k: at[k]}
                        if self.line_mismatch(effects, back) <= self.line_mismatch(effects, q) + 1e-3:
                            q = back
                    starts.append(q)
        if best is None:
            raise ParameterError(f"no valid model near the defaults of {', '.join(names)}")
        params = {**fixed, **best[1]}
        # the full fit from the end point's own line-core fit (cached), as any profile without a
        # start: it does not retry with floor modes raised (best's nuisance is that fit, or for
        # Brent's last evaluation a neighbour's, and the retry doubled the cost of every end point)
        ll, nf = self.profile(effects, params)
        return Fit(effects, params, ll, nf, len(names))

    def envelope_gradient(self, effects, params, names, nf, h, ll0, whittle=None):
        """Gradient of the line-core profile log-likelihood in the parameters ``names`` at
        ``params``, whose nuisance optimum is ``nf``: by the envelope theorem it is the partial
        derivative at the nuisance held, here by central differences of steps ``h`` (one-sided at a
        bound). Costs 2 k likelihood evaluations instead of 2 k nuisance fits. ``whittle``: the full
        likelihood instead of the line cores."""
        w = whittle or self.core
        g = np.zeros(len(names))
        npair = nf.pair.shape[1]
        for i, n in enumerate(names):
            vals = []
            for sgn in (1.0, -1.0):
                p = {**params, n: params[n] + sgn * h[i]}
                try:
                    md = self.modal(effects, p)
                    if w.pairs(md).shape[1] != npair:
                        raise ParameterError("the mode pairs changed")
                    vals.append(w.loglike(md, w.kernels(md), nf))
                except (ParameterError, np.linalg.LinAlgError):
                    vals.append(None)
            up, down = vals
            if up is not None and down is not None:
                g[i] = (up - down) / (2 * h[i])
            elif up is not None:
                g[i] = (up - ll0) / h[i]
            elif down is not None:
                g[i] = (ll0 - down) / h[i]
        return g

    def _gradient_search(self, effects, names, fixed, x0, scale, bounds, f, warm, fallback=True):
        """L-BFGS-B on the line-core profile likelihood with envelope gradients
        (:meth:`envelope_gradient`), in the units ``scale`` from ``x0`` (``f`` takes those units),
        each shrunk to one unit of curvature where the profile is far sharper than that at ``x0``;
        Nelder-Mead where it made no progress (``fallback``)."""
        h = 1e-4 * scale
        fun = f0 = f(np.zeros(len(names)))
        # precondition: a sensor tilt of 1e-6 rad puts the swing into z, so the profile is 1e8 times
        # sharper in xtalk_rx than in xtalk_rz per unit, L-BFGS-B's first curvature model came from
        # rx and it crawled in rz (gain < 1; Nelder-Mead then found the 1000 it missed). A direction
        # whose profile drops by more than PRECONDITION_RISE at PRECONDITION_STEP units either side
        # (2 cold fits; the curvature at the nuisance held is no guide, the nuisance absorbs a
        # sensor rotation about z) is shrunk to one unit of curvature.
        shrink = np.ones(len(names))
        if f0 < 1e300:
            for i in range(len(names)):
                e = np.zeros(len(names))
                e[i] = PRECONDITION_STEP
                up, down = f(e), f(-e)
                rise = 0.5 * (up + down) - f0
                if up < 1e300 and down < 1e300 and rise > PRECONDITION_RISE:
                    shrink[i] = PRECONDITION_STEP / np.sqrt(2.0 * rise)
            f(np.zeros(len(names)))  # (cached) the warm start back at x0

        def fg(v):
            u = v * shrink
            val = f(u)
            if val >= 1e300 or warm["x"] is None:
                return 1e300, np.zeros(len(u))
            params = {**fixed, **dict(zip(names, x0 + u * scale))}
            g = self.envelope_gradient(effects, params, names, warm["x"], h, -val)
            return val, -g * scale * shrink

        ub = [((lo - a) / (sc * sh), (hi - a) / (sc * sh)) for (lo, hi), a, sc, sh in zip(bounds, x0, scale, shrink)]
        v = np.zeros(len(names))
        stationary = False
        for attempt in range(2):  # a restart drops a curvature model built far from the optimum
            res = minimize(fg, v, jac=True, method="L-BFGS-B", bounds=ub,
                           options=dict(maxiter=60, ftol=1e-3 / max(abs(f0), 1.0), gtol=GTOL))
            if attempt == 0:
                stationary = res.nit == 0 and _stationary_in_bounds(res.x, res.jac, ub)
            if not res.fun < fun:
                break
            v, fun = res.x, res.fun
        u = v * shrink
        if fallback and not fun < f0 - 1.0 and not stationary:
            # no progress: far from any optimum the cold-start profile is too rough for a line
            # search (a misalignment on the right split circle but at the wrong azimuth); the
            # derivative-free search copes. Not from a start where the gradient is zero or pushes
            # every parameter against its bound (a loss at zero on a record without damping):
            # there the simplex only confirms the start (it gained at most 0.001 on the benchmark
            # record, at 93-209 cold fits each, a fifth of the diagnosis)
            u, fun = nelder_mead(lambda v: f(v), len(names), (1.0, 0.2), xatol=1e-3, fatol=0.05,
                                 maxfev=60 * len(names) + 20)
        f(u)  # leave the warm start at the chosen point
        return u, fun

    def polish(self, fit: Fit, names, error=None) -> Fit:
        """``fit`` with the parameters ``names`` refined on the full likelihood, warm-started from
        its nuisance (the searches run on the line cores with cold nuisance starts; the full
        likelihood also sees the skirts and the noise floor, and can be far sharper: a sensor
        rotation about z that turns a doublet's axes costs 150 on the cores and 6e4 here).
        L-BFGS-B with envelope gradients (:meth:`envelope_gradient`), each profile warm-started from
        the best nuisance so far. Never worse than ``fit``, neither in the likelihood nor in the
        error (see the end; ``error``: ``fit``'s, if known)."""
        names = tuple(names)
        if not names:
            return fit
        x0 = np.array([fit.parameters[n] for n in names])
        bounds = [self.bounds(fit.effects, n) for n in names]
        scale = np.array([_step(n, v, b) for n, v, b in zip(names, x0, bounds)])
        best = {"fit": fit}
        # each point once: L-BFGS-B asks for the same point again (its start, after a failed line
        # search), and a warm start from a better nuisance then gave it another value there (a
        # polish already at its optimum took 22 full-band fits instead of 6, chasing 0.003)
        seen = {}

        def fg(u):
            x = x0 + u * scale
            key = x.tobytes()
            if key not in seen:
                seen[key] = value(x)
            return seen[key]

        def value(x):
            if any(not (lo <= xi <= hi) for xi, (lo, hi) in zip(x, bounds)):
                return 1e300, np.zeros(len(x))
            params = {**fit.parameters, **dict(zip(names, x))}
            try:
                ll, nf = self.profile(fit.effects, params, start=best["fit"].nuisance)
            except (ParameterError, np.linalg.LinAlgError):
                return 1e300, np.zeros(len(x))
            if ll > best["fit"].loglike:
                best["fit"] = Fit(fit.effects, params, ll, nf, fit.n_fitted)
            g = self.envelope_gradient(fit.effects, params, names, nf, 1e-4 * scale, ll, self.whittle)
            return -ll, -g * scale

        ub = [((lo - a) / sc, (hi - a) / sc) for (lo, hi), a, sc in zip(bounds, x0, scale)]
        u = np.zeros(len(names))
        for _ in range(2):  # a restart drops a curvature model built far from the optimum
            before = best["fit"].loglike
            u = np.array([(best["fit"].parameters[n] - a) / sc for n, a, sc in zip(names, x0, scale)])
            # L-BFGS-B's first step is the gradient itself (its curvature model starts at the identity):
            # where the likelihood is sharp (1e6 per unit) that step left the bounds, or the models with
            # an equilibrium, and the line search gave up at once (a fit 22 sigma off the optimum).
            # Divided by its largest component the gradient moves at most one unit at first.
            c = max(float(np.max(np.abs(fg(u)[1]))), 1.0)
            minimize(lambda w: tuple(t / c for t in fg(w)), u, jac=True, method="L-BFGS-B", bounds=ub,
                     options=dict(maxiter=80, ftol=1e-3 / max(abs(before), 1.0), gtol=GTOL / c))
            if best["fit"].loglike < before + 0.01:
                break
        polished = best["fit"]
        # the likelihood takes the bins away from every line as sensor noise alone; a polish can gain
        # there by moving power into them (under eq. (1) the story's misalignment went from 36.0 /
        # -8.4 to 36.3 / -6.9 mrad, +57 000 on the likelihood's bins, with the swing modes driven
        # into a broadband floor 100 times the record's in x and y: 20 000 lower on all bins, error
        # 4.96 -> 5.90). The error sees every bin: a polish that raises it is not kept.
        if polished is not fit and self.evaluate(polished).error > (
                self.evaluate(fit).error if error is None or not np.isfinite(error) else error) * (1 + 1e-3):
            return fit
        return polished

    # -- scoring ------------------------------------------------------------------------------
    def compare(self, effects=()) -> "Comparison":
        """The model with ``effects`` fitted (their parameters and the nuisance) and scored."""
        effects = tuple(effects)
        return self.evaluate(self.fit(effects, tuple(n for e in resolve(effects) for n in e.fit_names())))

    def evaluate(self, fit: Fit) -> "Comparison":
        """Error, its breakdown, and the lines of the data against the modes of the fitted model
        (the last two kept: the polish and the diagnosis ask for the same fit in turn)."""
        for f, cmp in self._evaluated:
            if f is fit:
                return cmp
        cmp = _comparison(self, fit)
        self._evaluated = [(fit, cmp)] + self._evaluated[:1]
        return cmp


GTOL = 1e-10
"""Projected-gradient tolerance of the gradient searches [log-likelihood per search unit]."""


def _stationary_in_bounds(x, g, bounds, gtol=GTOL) -> bool:
    """Whether ``x`` is a stationary point of minimising with gradient ``g`` within ``bounds``:
    every component of ``g`` is zero (below ``gtol``) or points out of a bound ``x`` sits on."""
    lo, hi = np.array(bounds, float).T
    g = np.asarray(g, float)
    pushed = ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))
    return bool(np.all(pushed | (np.abs(g) <= gtol)))


PRECONDITION_STEP = 1e-3
"""Step [search units] of the curvature probe of :meth:`Problem._gradient_search`."""
PRECONDITION_RISE = 2.0
"""Least drop of the profile at that step [log-likelihood] to precondition a direction (below it the
probe measures the cold fits' jitter, a few hundredths)."""


def _step(name, value, bounds):
    """A first step for the simplex: 1 % of a nominal value, 1e-3 of an effect parameter's range."""
    lo, hi = bounds
    if name in ("theta0", "eta0", "a_theta0", "a_eta0"):
        return 0.01
    if name.startswith("xtalk_"):
        return 0.005
    if name.startswith("lever_"):
        return 1.0
    if name.startswith("loss_"):
        return 1e-3
    if value != 0:
        return 0.01 * abs(value) if lo > 0 else 0.05 * abs(value)
    return 1e-3 * (hi - lo)


CURVATURE_SIGMAS = 10.0
"""Finite-difference steps of the curvature [sigma]: 10 sigma changes the log-likelihood by 50, far
above the profile's jitter from the nuisance's local optima (a few units, which made 1-sigma steps
overestimate the errors 14-fold in the pull test), and well within its quadratic range."""
CURVATURE_MIN_RISE = 2.0
"""Least mean rise [log-likelihood units] of a curvature step (:func:`curvature`): below it the
step measures the profile's jitter."""


def curvature(f, x0, h0, max_rounds: int = 6):
    """Hessian of f at x0 by finite differences, the steps refined to :data:`CURVATURE_SIGMAS`
    sigma of -f's curvature.

    Made robust to the profile likelihood's faults (its jitter of a few units, and holes where a
    nuisance fit fell into a poor local optimum): a step whose mean rise (f(x+h) + f(x-h)) / 2 - f(x)
    stays below :data:`CURVATURE_MIN_RISE` measures jitter and grows tenfold; a side rising more
    than twice the other fell into a hole, and the other side alone gives the curvature; each
    cross term is the median of its four one-quadrant estimates (exact for a quadratic), of those
    within the bounds."""
    x0 = np.asarray(x0, float)
    h = np.asarray(h0, float).copy()
    k = len(x0)
    f0 = f(x0)
    for r in range(max_rounds):
        H = np.zeros((k, k))
        side = np.zeros((k, 2))  # f(x0 + h_i e_i), f(x0 - h_i e_i)
        rise = np.zeros(k)
        for i in range(k):
            e = np.zeros(k)
            e[i] = h[i]
            side[i] = f(x0 + e), f(x0 - e)
            up, down = side[i] - f0
            lo, hi = min(up, down), max(up, down)
            rise[i] = 0.5 * (up + down) if hi <= 2 * max(lo, 0.0) else lo
            H[i, i] = 2 * rise[i] / h[i] ** 2
        ok = (np.diag(H) > 0) & (rise >= CURVATURE_MIN_RISE)
        new_h = np.where(ok, CURVATURE_SIGMAS / np.sqrt(np.abs(np.diag(H))), h * 10)
        if (np.all(ok) and np.all(np.abs(np.log(new_h / h)) < np.log(3.0))) or r == max_rounds - 1:
            break  # the cross terms below use the same steps as the diagonal ones
        h = new_h
    for i in range(k):
        for j in range(i + 1, k):
            est = []
            for si in (1, -1):
                for sj in (1, -1):
                    x = x0.copy()
                    x[i] += si * h[i]
                    x[j] += sj * h[j]
                    fi, fj = side[i, 0 if si > 0 else 1], side[j, 0 if sj > 0 else 1]
                    fx = f(x)
                    # a quadrant beyond a bound (a loss stepped below zero) has no value: the others
                    # (a 10-sigma step of a loss of 0.0027 +- 0.00037 left the correlation NaN)
                    if np.isfinite(fx) and np.isfinite(fi) and np.isfinite(fj):
                        est.append((fx - fi - fj + f0) / (si * sj * h[i] * h[j]))
            H[i, j] = H[j, i] = float(np.median(est)) if est else np.nan
    return H


def nelder_mead(f, n, sizes, xatol, fatol, maxfev):
    """Minimise f over R^n from 0 by Nelder-Mead, restarted with a fresh simplex of each size in
    ``sizes`` (NM stalls in long valleys; a restart from where it stopped gets it moving again),
    each only where a step of its size along an axis improves on that point.

    Returns
    -------
    u : ndarray
        The minimiser.
    fun : float
        f(u).
    """
    u, fun = np.zeros(n), None
    for size in sizes:
        if fun is not None:
            # a restart only where a step of its size along some axis improves on where the last
            # run stopped (2 n evaluations): a simplex of that size around an optimum takes 50-140
            # evaluations to shrink onto it again (on the benchmark record 344 cold fits, a tenth
            # of the diagnosis, for a total gain of 0.016)
            probe = [u + s * size * e for e in np.eye(n) for s in (1.0, -1.0)]
            if not min(f(p) for p in probe) < fun:
                break
        res = minimize(f, u, method="Nelder-Mead",
                       options=dict(xatol=xatol, fatol=fatol, maxfev=maxfev,
                                    initial_simplex=u + size * np.vstack([np.zeros(n), np.eye(n)])))
        u, fun = res.x, res.fun
    return u, fun


def brent(f, xatol, fatol):
    """Minimise f over [-1, 1] by Brent's method (scipy's bounded one) from 0: to ``xatol``, or
    until the three lowest values seen lie within ``fatol`` of one another, the lowest between the
    other two (a profile that flat has no more than that to give; the re-estimate of a parameter
    the record hardly constrains took 22 evaluations to place its optimum to 1e-4 grid steps where
    the values over the bracket differed by 0.02).

    Returns
    -------
    u : float
        The best point seen (0 if none beat it).
    fun : float
        f(u).
    """
    seen = [(f(0.0), 0.0)]

    def g(u):
        seen.append((f(float(u)), float(u)))
        low = sorted(seen)[:3]
        # (the lowest between the other two: on a slope to the bracket's end they crowd there too)
        if len(low) == 3 and low[2][0] - low[0][0] < fatol and (low[1][1] - low[0][1]) * (low[2][1] - low[0][1]) < 0:
            raise _Flat
        return seen[-1][0]

    try:
        minimize_scalar(g, bounds=(-1.0, 1.0), method="bounded", options=dict(xatol=xatol))
    except _Flat:
        pass
    fun, u = min(seen)
    return u, fun


class _Flat(Exception):
    """Raised inside :func:`brent`'s objective to end the search."""


BRENT_FATOL = 1e-3
"""The 1-D searches stop where their three lowest values agree to this [log-likelihood]."""


@dataclass
class Mismatch:
    """One named way in which the model fails a line of the data."""

    kind: str
    frequency_hz: float
    channels: list
    detail: str

    def as_dict(self):
        return dict(kind=self.kind, frequency_hz=self.frequency_hz, channels=self.channels, detail=self.detail)


@dataclass
class Comparison:
    """The model against a record.

    Attributes
    ----------
    error : float
        Normalised deviance (module docstring): ~1 when the model explains the record.
    by_channel : dict
        Per channel, per band (label -> error of that channel's auto-spectrum alone, same normalisation).
    lines : list of Line
        Lines of the data.
    modes : list of dict
        The fitted model's modes: frequency [Hz], where its line stands in the sampled record
        (``apparent_hz``: folded into [0, fs / 2], the same below the Nyquist frequency), channels
        where its predicted line stands out.
    mismatches : list of Mismatch
    fit : Fit
    """

    error: float
    by_channel: dict
    lines: list
    modes: list
    mismatches: list
    fit: Fit

    def unexplained(self) -> list[dict]:
        """Lines the model does not explain: ``{"frequency_hz", "channels"}`` each."""
        out = {}
        for mm in self.mismatches:
            if mm.kind in ("missing line", "missing channel", "frequency off", "too broad", "too narrow"):
                key = round(mm.frequency_hz, 9)
                entry = out.setdefault(key, {"frequency_hz": mm.frequency_hz, "channels": []})
                entry["channels"] = sorted(set(entry["channels"]) | set(mm.channels),
                                           key=lambda c: OUTPUTS.index(c))
        return list(out.values())


def _every_bin(problem: Problem, fit: Fit):
    """The fitted model's modes and their line-shape kernels at every bin of the record's spectra."""
    md = problem.modal(fit.effects, fit.parameters)
    s = problem.spectra
    return md, problem.whittle.kernels(md, (np.arange(len(s.freqs)) + s.first_bin).astype(float))


def model_spectra(problem: Problem, fit: Fit):
    """The fitted model's expected Welch matrices at every bin of the record's spectra."""
    md, ker = _every_bin(problem, fit)
    return problem.whittle.expected(md, ker, fit.nuisance), md


def _band_label(lo, hi):
    return f"{lo:g}-{hi:g} Hz" if np.isfinite(hi) else f">{lo:g} Hz"


def _model_scores(problem: Problem, fit: Fit):
    """Per-bin deviance of the record against the fitted model, the model's diagonal (nb, nc) and
    the model's :class:`~peterfmu.likelihood.Modal`: from the native likelihood's terms where it
    is available (the deviance is 2 nu (log det S + tr(S^-1 P) - log det P - nc); 20 000 bins in
    0.05 s instead of 0.1 s, and a diagnosis scores every candidate), else from S itself."""
    s = problem.spectra
    nc = len(problem.channels)
    md, ker = _every_bin(problem, fit)
    try:
        native = problem.whittle.scores(md, ker, fit.nuisance, problem.all_bins)
    except np.linalg.LinAlgError:  # (S not positive definite by round-off: the numpy path copes)
        native = None
    if native is not None:
        terms, diag_m = native
        return 2.0 * s.nu * (terms - problem.logdet_p - nc), diag_m, md
    S = problem.whittle.expected(md, ker, fit.nuisance)
    return deviance(S, s.P, s.nu, problem.logdet_p), np.einsum("bii->bi", S).real, md


def _comparison(problem: Problem, fit: Fit) -> Comparison:
    s = problem.spectra
    d, diag_m, md = _model_scores(problem, fit)
    error = float(np.mean(d) / expected_deviance(s.nu, len(problem.channels)))
    diag_d = np.einsum("bii->bi", s.P).real
    ratio = diag_d / diag_m
    dch = 2 * s.nu * (ratio - np.log(ratio) - 1.0) / expected_deviance(s.nu, 1)
    by_channel = {}
    for i, ch in enumerate(problem.channels):
        by_channel[ch] = {}
        for lo, hi in zip(BANDS_HZ[:-1], BANDS_HZ[1:]):
            sel = (s.freqs >= lo) & (s.freqs < hi)
            if sel.any():
                by_channel[ch][_band_label(lo, hi)] = float(np.mean(dch[sel, i]))
    mism = []
    total_m = np.mean(diag_m / problem.floor, axis=1)
    total_d = np.mean(diag_d / problem.floor, axis=1)
    for ln in problem.lines:
        k = ln.bin
        near = np.abs(md.freqs_hz - ln.frequency_hz) / s.df
        cont_m = local_continuum(diag_m, k)
        contrast_m = diag_m[k] / np.maximum(cont_m, 1e-300)
        if near.min() > 3.0:
            mism.append(Mismatch("missing line", ln.frequency_hz, list(ln.channels),
                                 f"no mode within 3 bins ({3 * s.df:.3g} Hz); nearest "
                                 f"{md.freqs_hz[int(np.argmin(near))]:.6g} Hz"))
            continue
        level = diag_m[k] / diag_d[k]
        lacking = [c for c, r in zip(problem.channels, level) if c in ln.channels and r < 0.1]
        if lacking:
            mism.append(Mismatch("missing channel", ln.frequency_hz, lacking,
                                 "the data has the line in " + ", ".join(lacking)
                                 + " where the model cannot put it (model/data power at the line "
                                 + ", ".join(f"{level[problem.channels.index(c)]:.2g}" for c in lacking) + ")"))
        extra = [c for c, r in zip(problem.channels, contrast_m) if c not in ln.channels and r > 10 * max(
            ln.contrast[c], 1.0) and r > 10]
        if extra:
            mism.append(Mismatch("extra channel", ln.frequency_hz, extra,
                                 "the model puts the line into " + ", ".join(extra) + " where the data has none"))
        pos_m, w_m = peak_shape(total_m, k)
        pos_d, w_d = peak_shape(total_d, k)
        nsig = abs(pos_m - pos_d) * s.df / ln.sigma_hz
        if nsig > 5.0:
            mism.append(Mismatch("frequency off", ln.frequency_hz, list(ln.channels),
                                 f"model line at {(pos_m + s.first_bin) * s.df:.7g} Hz, data at "
                                 f"{ln.frequency_hz:.7g} Hz: {nsig:.1f} sigma"))
        if w_d > 1.5 * w_m and w_d > 2.5:
            mism.append(Mismatch("too broad", ln.frequency_hz, list(ln.channels),
                                 f"data line {w_d * s.df:.3g} Hz wide (FWHM), model {w_m * s.df:.3g} Hz: "
                                 "a width the model cannot make"))
        elif w_m > 1.5 * w_d and w_m > 2.5:
            mism.append(Mismatch("too narrow", ln.frequency_hz, list(ln.channels),
                                 f"model line {w_m * s.df:.3g} Hz wide, data {w_d * s.df:.3g} Hz"))
    modes = []
    for f, f_phys in zip(md.freqs_hz, md.physical_hz):
        k = int(round(f / s.df)) - s.first_bin
        if 0 <= k < len(s.freqs):
            cont = local_continuum(diag_m, k)
            chans = [ch for ch, r in zip(problem.channels, diag_m[k] / np.maximum(cont, 1e-300)) if r > 10]
        else:
            chans = []
        modes.append({"frequency_hz": float(f_phys), "apparent_hz": float(f), "channels": chans})
    return Comparison(error, by_channel, problem.lines, modes, mism, fit)


def compare(measurement, model="single", effects=(), overrides=None, segment_s=None) -> Comparison:
    """Fit the model with ``effects`` (their parameters and the nuisance) to ``measurement`` and
    score it (see :class:`Comparison`); ``segment_s``: see :func:`welch_segment`."""
    return Problem(measurement, model, overrides, segment_s=segment_s).compare(effects)
