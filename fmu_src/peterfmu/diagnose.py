"""Diagnosis: which physical effects does a record need beyond the model? On the exact likelihood
(:mod:`peterfmu.kalman`, :mod:`peterfmu.exact`).

1. Fit the baseline: the model with its noise levels (:class:`peterfmu.exact.Problem`).
2. Each step, for every candidate not yet selected (an effect of the catalogue or a re-estimate of a
   nominal parameter, :mod:`peterfmu.candidates`): its score statistic at the current model, then a
   fit of its own parameters with the noise held (from its defaults and, where its parameters move
   lines, from starts that put the model's modes on the record's lines); the best few of those
   (:data:`FULL_FITS`) are fitted again with every noise level free (from the spectral starts too
   where the current model leaves a line unexplained), and so is the candidate that
   gains most with the noise held at the record's spectral levels for the current model (where no
   level has been bent to make up for a missing effect), where that gain passes its threshold.
3. Forward selection: the candidate with the largest likelihood ratio ``LR = 2 (l_new - l_old)`` of
   the full fits is added while LR exceeds the chi-square quantile of its number of parameters at
   ``p = ALPHA / (number of candidates)`` (Bonferroni over the candidates tried in a step).
4. The error of every model (:mod:`peterfmu.residuals`) on the same bins, and the lines the final
   model still does not explain, with a physical hint where one applies.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.stats import chi2

from .candidates import EXACTLY_DEGENERATE, candidate, candidates
from .exact import INVALID, FitError, NoiseSpec, Problem, describe_flat, guarded, one_blas_thread
from .parameters import ParameterError
from .residuals import compare_fit
from .spectral import apparent_hz

ALPHA = 0.01
"""Family-wise false-selection probability of one forward step."""
FULL_FITS = 2
"""Candidates per step whose fit with the noise held ranks best, fitted again with the noise free."""
RUNNER_UP = 0.5
"""The second of them only where its likelihood ratio with the noise held is at least this share of
the first's (the noise-held ratio is a lower bound of the full one, and has ranked as it does)."""
TIE_LOGLIKE = 1.0
"""Log-likelihood difference below which two fits of an exactly degenerate pair count as a tie."""


@dataclass
class Step:
    """One model of the diagnosis: its name, its error, its fitted parameters."""

    name: str
    error: float
    parameters: dict
    loglike: float
    lr: float = 0.0
    threshold: float = 0.0
    note: str = ""
    unexplained: list = field(default_factory=list)
    """Lines [Hz] this model alone still does not explain (candidates only)."""
    score: float = float("nan")
    """The candidate's score statistic at the model before it (noise held)."""
    sigmas: dict = field(default_factory=dict)
    line_errors: list = field(default_factory=list)
    correlation: dict = field(default_factory=dict)
    """{"names": [...], "matrix": [[...]]}: the correlation of the fitted parameters (final step)."""
    flat: dict = field(default_factory=dict)
    """Where the final step's information is not definite, the combination log L is flat along
    (:attr:`peterfmu.exact.Covariance.flat`)."""

    def as_dict(self):
        out = {"name": self.name, "error": self.error, "parameters": self.parameters, "loglike": self.loglike,
               "lr": self.lr, "threshold": self.threshold, "score": _finite(self.score),
               "line_errors": self.line_errors}
        if self.sigmas:
            out["sigmas"] = {k: _finite(v) for k, v in self.sigmas.items()}
        if self.correlation:
            out["correlation"] = {"names": self.correlation["names"],
                                  "matrix": [[_finite(c) for c in row] for row in self.correlation["matrix"]]}
        if self.flat:
            out["flat_direction"] = dict(self.flat)
        if self.note:
            out["note"] = self.note
        return out


def _finite(v):
    return float(v) if v is not None and np.isfinite(v) else None


@dataclass
class Diagnosis:
    """Result of :func:`diagnose` (``as_json`` gives the documented JSON object)."""

    model: str
    convention: str
    baseline: Step
    candidates: list
    selected: list
    unexplained: list
    comparisons: list = field(default_factory=list, repr=False)
    problem: Problem = field(default=None, repr=False)
    seconds: float = 0.0
    rejected: Step | None = None
    """The best candidate of the step that stopped the selection (its LR below its threshold), or
    None where the catalogue ran out or no candidate could be fitted."""
    base: tuple = ()
    """Candidates the baseline already holds (``diagnose(base=...)``)."""

    def as_json(self) -> dict:
        return {"baseline_error": self.baseline.error,
                "baseline": self.baseline.as_dict(),
                "candidates": [c.as_dict() for c in self.candidates],
                "selected": [s.as_dict() for s in self.selected],
                "unexplained": [{"frequency_hz": u["frequency_hz"], "channels": u["channels"]}
                                for u in self.unexplained],
                "model": self.model, "convention": self.convention,
                "hints": {f"{u['frequency_hz']:.6g}": u.get("hint", "") for u in self.unexplained},
                "rejected": self.rejected.as_dict() if self.rejected is not None else None,
                "base": list(self.base), "threshold_alpha": ALPHA, "seconds": self.seconds}


def threshold(k: int, n_candidates: int) -> float:
    """LR a candidate with k parameters must exceed (chi-square at p = ALPHA / n_candidates)."""
    return float(chi2.isf(ALPHA / max(n_candidates, 1), k))


def prefer(ranked):
    """``ranked`` (tuples of a Candidate, its fit's log-likelihood, ...; best first) with each member of
    an exactly degenerate pair (:data:`peterfmu.candidates.EXACTLY_DEGENERATE`) that ties with its
    partner placed before it if it is the usual suspect: which of the two a record "prefers" is
    round-off, so the choice is stated instead (the step's note names the other)."""
    out = list(ranked)
    for first, second in EXACTLY_DEGENERATE:
        names = [t[0].name for t in out]
        if first in names and second in names:
            i, j = names.index(second), names.index(first)
            if i < j and out[j][1] > out[i][1] - TIE_LOGLIKE:
                out.insert(i, out.pop(j))
    return out


def hint(freq, chans, modes_hz, model: str, fs: float = np.inf, df: float = 0.0, kind: str = "in the record") -> str:
    """A physical hint for a line the model does not explain (``modes_hz``: the modes' physical
    frequencies; ``freq`` and the combinations are compared where they stand in a record sampled
    at ``fs``, i.e. aliased above fs / 2; ``df``: the record's resolution [Hz])."""
    def seen(f):
        return float(apparent_hz(f, fs)) if np.isfinite(fs) else f

    if kind == "added by the model":
        return ("the model puts a line here that the record lacks: a channel or a coupling the model has "
                "and the apparatus has not")
    swing = [f for f in modes_hz if 0.1 < f < 2.0]
    for f in swing:
        if abs(freq - seen(2 * f)) < 0.01 * f and "z" in chans:
            return ("z at twice a swing frequency: second-order vertical motion of the swing "
                    "(z ~ -l (theta^2 + eta^2) / 2), outside a linear model")
    near_mode = [f for f in modes_hz if abs(freq - seen(f)) < max(0.005 * freq, 3 * df)]
    if not near_mode:
        for a in modes_hz:
            for b in modes_hz:
                if a < b and (abs(freq - seen(a + b)) < 0.005 * freq or abs(freq - seen(b - a)) < 0.005 * freq) \
                        and freq > 0.01:
                    return f"at the sum or difference of modes {a:.4g} and {b:.4g} Hz: nonlinear mixing"
    if near_mode:
        return ("at a mode of the model, still in the innovations: its frequency, width or channels are off "
                "(re-estimate kappa_t, l0, kappa_b; damping; a doublet; readout mixing)")
    if model == "single" and any(0.2 < freq / f < 0.9 for f in swing) and freq > 0.1:
        return "no mode near: possibly the crossbar's own swing (try --model double) or an external disturbance"
    return "no mode of the model near: an unmodelled degree of freedom or an external disturbance"


def score_statistic(pb: Problem, effects, names, params, levels) -> float:
    """The score statistic of ``names`` at ``params`` with the noise held: g' I^+ g with g and I the
    gradient and the negative Hessian of log L in those parameters, by differences with steps of
    half a standard error (:meth:`peterfmu.exact.Problem._scales`): central in the interior,
    one-sided (x, x + h, x + 2h) at a bound of the range (a loss or an anisotropy of zero, where the
    null model usually is). At a bound only an ascent into the range counts (the one-sided test: a
    gradient pointing out of the range contributes nothing); a direction the record does not see
    there (the anisotropy's angle at zero anisotropy) is left out by the pseudo-inverse. NaN where
    a probe leaves the model's validity."""
    x0 = np.array([params[n] for n in names], float)
    bounds = [pb.bounds(effects, n) for n in names]

    f = guarded(lambda x: pb.profile(effects, {**params, **dict(zip(names, x))}, levels)[0], bounds)
    f0 = f(x0)
    h = pb._scales(f, x0, bounds, f0)
    k = len(x0)
    # per parameter the direction of its steps: +1 (interior, at the lower bound) or -1 (at the upper)
    side = np.array([1.0 if x0[i] + 2 * h[i] <= bounds[i][1] else -1.0 for i in range(k)])
    inner = np.array([x0[i] - h[i] >= bounds[i][0] and x0[i] + h[i] <= bounds[i][1] for i in range(k)])
    pts = []
    for i in range(k):
        for m in ((1.0, -1.0) if inner[i] else (1.0, 2.0)):
            x = x0.copy()
            x[i] += (m if inner[i] else side[i] * m) * h[i]
            pts.append(x)
    for i in range(k):
        for j in range(i + 1, k):
            x = x0.copy()
            x[i] += side[i] * h[i]
            x[j] += side[j] * h[j]
            pts.append(x)
    vals = pb._map(f, pts)
    if not np.all(np.isfinite(vals)):
        return float("nan")
    g, H = np.zeros(k), np.zeros((k, k))
    f1 = np.zeros(k)  # f at one step along each axis, in the direction side[i]
    for i in range(k):
        a, b = vals[2 * i], vals[2 * i + 1]
        if inner[i]:  # f(+h), f(-h)
            g[i] = (a - b) / (2 * h[i])
            H[i, i] = (a + b - 2 * f0) / h[i] ** 2
            f1[i] = a if side[i] > 0 else b
        else:  # f(x + s h), f(x + 2 s h): second-order one-sided differences
            g[i] = side[i] * (-3 * f0 + 4 * a - b) / (2 * h[i])
            H[i, i] = (f0 - 2 * a + b) / h[i] ** 2
            f1[i] = a
    m = 2 * k
    for i in range(k):
        for j in range(i + 1, k):
            # f(x + s_i h_i + s_j h_j) = f0 + g_i s_i h_i + g_j s_j h_j + (H_ii h_i^2 + 2 H_ij s_i s_j h_i h_j
            # + H_jj h_j^2) / 2: H_ij from the point and the two axis points
            H[i, j] = H[j, i] = (vals[m] - f1[i] - f1[j] + f0) / (side[i] * side[j] * h[i] * h[j])
            m += 1
    keep = np.array([inner[i] or g[i] * side[i] > 0 for i in range(k)])  # at a bound: ascent into the range
    if not keep.any():
        return 0.0
    gk, info = g[keep], -H[np.ix_(keep, keep)]
    w, V = np.linalg.eigh(0.5 * (info + info.T))
    pos = w > 1e-9 * max(w.max(), 0.0) if w.max() > 0 else np.zeros(len(w), bool)
    if not pos.any():  # no direction the record sees to first order: 0 where log L is flat there too
        return 0.0 if np.all(np.abs(gk) * h[keep] < 0.5) else float("nan")
    proj = V[:, pos].T @ gk
    return float(np.sum(proj ** 2 / w[pos]))


def _merge(a, b):
    return tuple(dict.fromkeys(tuple(a) + tuple(b)))


def _held_fit(pb, effects, names, fixed, starts, levels):
    """The best fit of ``names`` from ``starts`` with the noise held at ``levels``, or None."""
    return pb.fit_best(effects, names, [({**fixed, **st}, levels) for st in starts], free_noise=False)


def _try(c, pb, current, spectral):
    """The candidate ``c`` on top of ``current``: (score, fit with the noise held at the current
    levels, LR with the noise held at the record's spectral levels ``spectral`` = (levels, the
    current model's log L there), "") or (nan, None, nan, the reason there is no fit)."""
    effects = _merge(current.effects, c.effects)
    fixed = dict(current.parameters)
    try:
        starts = pb.starts(effects, c.fit, fixed)
        score = score_statistic(pb, effects, c.fit, {**fixed, **starts[0]}, current.levels)
        best = _held_fit(pb, effects, c.fit, fixed, starts, current.levels)
        lr_spec = float("nan")
        if spectral is not None:
            g = _held_fit(pb, effects, c.fit, fixed, starts, spectral[0])
            lr_spec = 2 * (g.loglike - spectral[1]) if g is not None else float("nan")
        return score, best, lr_spec, ""
    except (ParameterError, FitError, np.linalg.LinAlgError) as e:
        return float("nan"), None, float("nan"), str(e)


def _spectral(pb, current):
    """(the record's spectral noise levels for the current model, its log L there), or None."""
    try:
        levels = pb.noise_start(current.effects, current.parameters)
        return levels, pb.profile(current.effects, current.parameters, levels)[0]
    except (FitError, *INVALID):
        return None


def _full_fit(pb, f, lacking: bool = True):
    """``f`` fitted again with every noise level free, from its own levels and, where the model
    before it ``lacking`` a line the record has (one it left unexplained), also from both of the
    record's spectral starts for its model (:meth:`peterfmu.exact.Problem.noise_start`: a model
    that lacked a line left some levels at the ends of their ranges; the joint fit from there can
    stay in a worse optimum, and from each spectral start in another one): the best, never below
    ``f``. Where the model before explained every line, its noise has the one optimum near its
    levels, which ``f`` holds (on the bench's 2 h, 25 Hz record all three starts of the second
    step's candidates end within 0.01 of each other, the spectral ones after 10 to 60 iterations
    instead of 2)."""
    return pb.free_noise(f, spectral=lacking)


def _sigmas(pb, fit):
    """(sigma per fitted parameter, their correlation {"names", "matrix"}, the flat combination where
    the information is not definite) from the observed information."""
    if not fit.names:
        return {}, {}, {}
    names = list(fit.names)
    try:
        cov = pb.covariance(fit, sandwich=False)
    except (ParameterError, FitError, np.linalg.LinAlgError):
        return {n: float("nan") for n in names}, {}, {}
    sig = {n: float("nan") if n in cov.unconstrained else cov.sigma(n) for n in names}
    return sig, {"names": names, "matrix": cov.correlation(names).tolist()}, cov.flat


def _line_errors(cmp):
    return [{"frequency_hz": ln.frequency_hz, "error": ln.error} for ln in cmp.lines]


@one_blas_thread
def diagnose(measurement, model="single", overrides=None, names=None, max_steps: int = 4,
             progress=None, workers: int | None = None, noise: NoiseSpec | None = None,
             segment_s: float | None = None, base=()) -> Diagnosis:
    """Run the diagnosis of the module docstring on ``measurement``.

    Parameters
    ----------
    measurement : Measurement
    model : {"single", "double"}
    overrides : dict, optional
        Fixed parameter values (e.g. ``{"paper_eq1": True}``).
    names : sequence of str, optional
        Candidates to try (default: the whole catalogue and the re-estimates).
    max_steps : int
        Most effects selected.
    progress : callable, optional
        Called with a line of text per fit.
    workers : int, optional
        Threads for the likelihood's evaluations (default: the CPUs available).
    noise : NoiseSpec, optional
        Readout-noise states of the model (default: white noise and an offset per channel).
    segment_s : float, optional
        Welch segment length [s] of the spectra that find the record's lines.
    base : sequence of str, optional
        Candidates known to be in the record: the baseline is the model with them, fitted (their
        parameters and the noise, as :func:`peterfmu.fitting.fit` does), and the selection goes on
        from there (the null of the first step is that model).
    """
    t_start = time.perf_counter()
    say = progress or (lambda s: None)
    base_c = [candidate(n, model) for n in base]
    cands = [candidate(n, model) for n in names] if names else candidates(model)  # bad names fail first
    cands = [c for c in cands if all(c.name != b.name for b in base_c)]
    pb = Problem(measurement, model, overrides, noise, threads=workers, segment_s=segment_s)
    conv = "paper_eq1" if pb.values(()).values["paper_eq1"] else "consistent"
    if base_c:
        effects = _merge((), [e for b in base_c for e in b.effects])
        fit_names = tuple(dict.fromkeys(n for b in base_c for n in b.fit))
        current = pb.fit_everything(effects, fit_names)
        if current is None:
            raise FitError(f"no valid model at any start of the fit of the base {', '.join(base)}")
    else:
        current = pb.fit()
    cmp = compare_fit(pb, current)
    baseline = Step("baseline", cmp.error, {n: float(current.parameters[n]) for n in current.names}, current.loglike,
                    line_errors=_line_errors(cmp))
    say(f"baseline: error {baseline.error:.4g}, log L {current.loglike:.8g}")
    comparisons = [cmp]
    singles, selected, chosen = [], [], list(base_c)
    rejected = None
    remaining = list(cands)
    for step in range(max_steps):
        if not remaining:
            break
        thr_n = len(remaining)
        tried, spec_lr = [], {}
        spectral = _spectral(pb, current)
        def attempt(c):
            t0 = time.perf_counter()
            return (*_try(c, pb, current, spectral), time.perf_counter() - t0)

        for c, (score, f, lr_spec, err, seconds) in zip(remaining, pb.map(attempt, remaining)):
            if err:
                say(f"  {c.name}: no fit ({err})")
            spec_lr[c.name] = lr_spec
            ll = f.loglike if f is not None else -np.inf
            tried.append((c, ll, score, f))
            say(f"  {c.name}: score {score:.4g}, LR (noise held) {2 * (ll - current.loglike):.4g}, "
                f"at the spectral levels {spec_lr[c.name]:.4g} ({seconds:.1f} s)")
        ranked = prefer(sorted(tried, key=lambda t: -t[1]))
        top = ranked[0][1] - current.loglike if ranked else 0.0
        # (the runner-up only where its LR with the noise held is of the leader's order)
        picked = [t for i, t in enumerate(ranked[:FULL_FITS])
                  if t[3] is not None and (i == 0 or t[1] - current.loglike > RUNNER_UP * top)]
        # and the leader at the spectral levels, where that LR passes its threshold
        lead = max(tried, key=lambda t: np.nan_to_num(spec_lr[t[0].name], nan=-np.inf), default=None)
        if (lead is not None and lead[3] is not None and all(t[0] is not lead[0] for t in picked)
                and spec_lr[lead[0].name] > threshold(len(lead[0].fit), thr_n)):
            picked.append(lead)
        full = []
        lacking = bool(comparisons[-1].unexplained)
        for c, ll, score, f in picked:
            g = _full_fit(pb, f, lacking)
            full.append((c, g.loglike, score, g))
            say(f"  {c.name}: LR {2 * (g.loglike - current.loglike):.4g} (noise free)")
        if step == 0:  # the candidates table: each alone on the baseline
            fits = [next((t[3] for t in full if t[0] is c), f) for c, ll, score, f in ranked]
            cmps = pb.map(lambda g: None if g is None else compare_fit(pb, g), fits)
            for (c, ll, score, f), g, cc in zip(ranked, fits, cmps):
                if g is None:
                    singles.append(Step(c.name, float("nan"), {}, -np.inf, float("nan"),
                                        threshold(len(c.fit), thr_n), score=score))
                    continue
                singles.append(Step(c.name, cc.error, {n: float(g.parameters[n]) for n in c.fit}, g.loglike,
                                    2 * (g.loglike - current.loglike), threshold(len(c.fit), thr_n),
                                    unexplained=[u["frequency_hz"] for u in cc.unexplained], score=score,
                                    line_errors=_line_errors(cc)))
        if not full:
            break
        c, ll, score, fit = prefer(sorted(full, key=lambda t: -t[1]))[0]
        lr = 2 * (fit.loglike - current.loglike)
        thr = threshold(len(c.fit), thr_n)
        say(f"step {step + 1}: best {c.name}, LR {lr:.4g} (threshold {thr:.3g})")
        if not lr > thr:
            rejected = Step(c.name, float("nan"), {n: float(fit.parameters[n]) for n in fit.names}, fit.loglike,
                            lr, thr, score=score)
            break
        # every selected parameter refitted together with the noise
        names_all = tuple(dict.fromkeys(n for cc in chosen + [c] for n in cc.fit))
        if names_all != tuple(fit.names):
            fit = _full_fit(pb, replace(fit, names=names_all))  # (every start: the next step's null)
        cmp = compare_fit(pb, fit)
        chosen.append(c)
        tied = [t[0].name for t in full if t[0] is not c and t[1] > fit.loglike - TIE_LOGLIKE]
        note = ("indistinguishable here from " + ", ".join(tied) + (f": {c.degeneracy}" if c.degeneracy else "")
                if tied else "")
        selected.append(Step(c.name, cmp.error, {n: float(fit.parameters[n]) for n in names_all}, fit.loglike,
                             lr, thr, note, score=score, line_errors=_line_errors(cmp)))
        comparisons.append(cmp)
        current = fit
        remaining = [r for r in remaining if r is not c]
        say(f"  + {c.name}: error {comparisons[-2].error:.4g} -> {cmp.error:.4g}")
    if selected:
        selected[-1].sigmas, selected[-1].correlation, selected[-1].flat = _sigmas(pb, current)
    final = comparisons[-1]
    modes_hz = [mm["frequency_hz"] for mm in final.modes]
    unexplained = []
    for u in final.unexplained:
        u = dict(u)
        u["hint"] = hint(u["frequency_hz"], u["channels"], modes_hz, model, pb.fs, pb.spectra.df, u["kind"])
        unexplained.append(u)
    singles.sort(key=lambda s: -s.lr if np.isfinite(s.lr) else np.inf)
    return Diagnosis(model, conv, baseline, singles, selected, unexplained, comparisons, pb,
                     time.perf_counter() - t_start, rejected, tuple(b.name for b in base_c))


def _sigma_text(sigma) -> str:
    if sigma is None:
        return ""
    return f" +- {sigma:.2g}" if np.isfinite(sigma) else " (not constrained alone)"


def format_diagnosis(d: Diagnosis) -> str:
    """The readable table printed without ``--json``."""
    pb = d.problem
    out = [f"model: {d.model} ({d.convention}); record: {pb.m.path}, {pb.m.duration:g} s at "
           f"{pb.m.fs:g} Hz, channels {', '.join(pb.channels)}",
           f"likelihood: exact (Kalman filter); noise fitted: {', '.join(pb.level_names)}", "",
           f"baseline error {d.baseline.error:.4g}   (about 1: the model explains the record to its noise)", "",
           "candidates alone, best first:",
           f"  {'name':<20}{'error':>10}{'LR':>12}{'needs':>9}{'score':>11}  {'still unexplained [Hz]':<24}fitted"]
    for c in d.candidates:
        par = ", ".join(f"{k}={v:.6g}" for k, v in c.parameters.items())
        miss = " ".join(f"{f:.4g}" for f in c.unexplained) or "-"
        out.append(f"  {c.name:<20}{c.error:>10.4g}{c.lr:>12.4g}{c.threshold:>9.3g}{c.score:>11.4g}  {miss:<24}{par}")
    out += ["", "forward selection:"]
    if not d.selected:
        out.append("  nothing selected: no candidate pays for its parameters")
    prev = d.baseline.error
    for s in d.selected:
        par = ", ".join(f"{k}={v:.6g}" + _sigma_text(s.sigmas.get(k)) for k, v in s.parameters.items())
        out.append(f"  + {s.name:<18} error {prev:.4g} -> {s.error:.4g}  (LR {s.lr:.4g} > {s.threshold:.3g})  {par}")
        if s.note:
            out.append(f"      {s.note}")
        if s.flat:
            out.append(f"      {describe_flat(s.flat)}")
        prev = s.error
    out += ["", "unexplained lines:" if d.unexplained else "unexplained lines: none"]
    for u in d.unexplained:
        out.append(f"  {u['frequency_hz']:.6g} Hz in {', '.join(u['channels'])}: {u['hint']}")
    return "\n".join(out)
