"""Diagnosis (issue #5): which physical effects does a record need beyond the model?

1. Fit the baseline (the model with nuisance parameters only).
2. Fit each candidate alone (an effect of the catalogue, or a re-estimate of one nominal parameter)
   and rank them by their error.
3. Forward selection: add the best remaining candidate (the lowest error with the model so far,
   each candidate refitted in its presence) while its likelihood-ratio statistic
   ``LR = 2 (l_new - l_old)`` exceeds the chi-square quantile of its number of parameters at
   ``p = 0.01 / (number of candidates)`` (Bonferroni over the candidates tried in a step). An
   effect that does not pay for its parameters is not selected.
4. List the lines the final model still does not explain, with a physical hint where one applies.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from .compare import EXACTLY_DEGENERATE, Comparison, Fit, Problem, candidate, candidates
from .parameters import ParameterError
from .spectral import apparent_hz

ALPHA = 0.01
"""Family-wise false-selection probability of one forward step."""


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

    def as_dict(self):
        return {"name": self.name, "error": self.error, "parameters": self.parameters}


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

    def as_json(self) -> dict:
        return {"baseline_error": self.baseline.error,
                "candidates": [c.as_dict() for c in self.candidates],
                "selected": [s.as_dict() for s in self.selected],
                "unexplained": [{"frequency_hz": u["frequency_hz"], "channels": u["channels"]}
                                for u in self.unexplained],
                "model": self.model, "convention": self.convention,
                "hints": {f"{u['frequency_hz']:.6g}": u.get("hint", "") for u in self.unexplained}}


def _fitted(fit: Fit, names) -> dict:
    return {n: float(fit.parameters[n]) for n in names}


def _no_worse(fit: Fit, reference: Fit, c) -> Fit:
    """A candidate's fit, or the reference model with the candidate at its defaults when the search
    ended below the reference (the candidate's defaults leave the model unchanged)."""
    if fit.loglike >= reference.loglike:
        return fit
    defaults = {n: fit.parameters[n] for n in c.fit}
    return Fit(tuple(dict.fromkeys(reference.effects + c.effects)),
               {**fit.parameters, **reference.parameters, **{n: _default(n, fit) for n in defaults}},
               reference.loglike, reference.nuisance, fit.n_fitted)


def _near(fit: Fit, names):
    """The values of ``names`` in ``fit``, or None where the fit failed (NaN)."""
    near = _fitted(fit, names)
    return near if all(np.isfinite(v) for v in near.values()) else None


def _default(name, fit):
    from .effects import CATALOGUE
    from .parameters import PARAMETERS
    for e in fit.effects:
        for p in CATALOGUE[e].params:
            if p.name == name:
                return p.default
    return PARAMETERS[name].default if PARAMETERS[name].default is not None else fit.parameters[name]


TIE_LOGLIKE = 1.0
"""Log-likelihood difference below which two fits of an exactly degenerate pair count as a tie."""


def prefer(ranked):
    """``ranked`` (tuples of a Candidate, its Fit, ...; best first) with each member of an exactly
    degenerate pair (:data:`peterfmu.compare.EXACTLY_DEGENERATE`) that ties with its partner
    placed before it if it is the usual suspect: which of the two a record "prefers" is the
    search's round-off, so the choice is stated instead (the step's note names the other)."""
    out = list(ranked)
    for first, second in EXACTLY_DEGENERATE:
        names = [t[0].name for t in out]
        if first in names and second in names:
            i, j = names.index(second), names.index(first)
            if i < j and out[j][1].loglike > out[i][1].loglike - TIE_LOGLIKE:
                out.insert(i, out.pop(j))
    return out


def threshold(k: int, n_candidates: int) -> float:
    """LR a candidate with k parameters must exceed (chi-square at p = ALPHA / n_candidates)."""
    return float(chi2.isf(ALPHA / max(n_candidates, 1), k))


def hint(freq, chans, modes_hz, comparison: Comparison, model: str, fs: float = np.inf) -> str:
    """A physical hint for a line the model does not explain (``modes_hz``: the modes' physical
    frequencies; ``freq`` and the combinations are compared where they stand in a record sampled
    at ``fs``, i.e. aliased above fs / 2)."""
    def seen(f):
        return float(apparent_hz(f, fs)) if np.isfinite(fs) else f

    swing = [f for f in modes_hz if 0.1 < f < 2.0]
    for f in swing:
        if abs(freq - seen(2 * f)) < 0.01 * f and "z" in chans:
            return ("z at twice a swing frequency: second-order vertical motion of the swing "
                    "(z ~ -l (theta^2 + eta^2) / 2), outside a linear model")
    near_mode = any(abs(freq - seen(f)) < 0.005 * freq for f in modes_hz)  # then a and b would be f and ~0
    for a in ([] if near_mode else modes_hz):
        for b in modes_hz:
            if a < b and (abs(freq - seen(a + b)) < 0.005 * freq or abs(freq - seen(b - a)) < 0.005 * freq) \
                    and freq > 0.01:
                return f"at the sum or difference of modes {a:.4g} and {b:.4g} Hz: nonlinear mixing"
    kinds = {mm.kind for mm in comparison.mismatches if abs(mm.frequency_hz - freq) < 1e-9}
    if "too broad" in kinds:
        return "broader than the model's line: damping (effect 'damping') or an unresolved doublet"
    if "frequency off" in kinds:
        return "near a mode but off in frequency: re-estimate the parameter that sets it (kappa_t, l0, kappa_b)"
    if "missing channel" in kinds:
        return ("a mode's line in a channel the model keeps it out of: readout mixing (sensor_crosstalk) "
                "or a coupling the model lacks")
    if model == "single" and any(0.2 < freq / f < 0.9 for f in swing) and freq > 0.1:
        return "no mode near: possibly the crossbar's own swing (try --model double) or an external disturbance"
    return "no mode of the model near: an unmodelled degree of freedom or an external disturbance"


_PROBLEM = None


def _fit_job(job):
    effects, names, fixed, near, score, ref = job
    t0 = time.perf_counter()
    try:
        fit = _PROBLEM.fit(effects, names, fixed=fixed, near=near)
    except (np.linalg.LinAlgError, ParameterError):
        # the candidate's model went numerically singular (a spectral matrix lost definiteness):
        # it counts as no improvement (_no_worse puts the reference model in its place)
        return Fit(tuple(effects), {**(fixed or {}), **{n: np.nan for n in names}}, -np.inf), np.nan, \
            time.perf_counter() - t0, []
    # (a fit below the reference model is replaced by it: its own score would be thrown away)
    cmp = _PROBLEM.evaluate(fit) if score and fit.loglike >= ref else None
    err, missing = (cmp.error, [u["frequency_hz"] for u in cmp.unexplained()]) if cmp else (float("nan"), [])
    return fit, err, time.perf_counter() - t0, missing


def _map_fits(pb, jobs, workers, score=True, cost=None, ref=-np.inf):
    """Fit the jobs (effects, names, fixed, near), in ``workers`` forked processes when > 1, the most
    costly first (``cost``: an estimate per job), so that no long fit starts last; results in the
    order of ``jobs``. Fits below the log-likelihood ``ref`` (the reference model's) are not
    scored: their error is NaN."""
    global _PROBLEM
    _PROBLEM = pb
    jobs = [(*j, score, ref) for j in jobs]
    if workers > 1 and len(jobs) > 1:
        import multiprocessing as mp
        order = np.argsort(-np.asarray(cost, float), kind="stable") if cost is not None else np.arange(len(jobs))
        with mp.get_context("fork").Pool(min(workers, len(jobs))) as pool:
            done = pool.map(_fit_job, [jobs[i] for i in order], chunksize=1)
        out = [None] * len(jobs)
        for i, r in zip(order, done):
            out[i] = r
        return out
    return [_fit_job(j) for j in jobs]


def default_workers() -> int:
    import os
    return max(1, min(len(os.sched_getaffinity(0)), 8))


def diagnose(measurement, model="single", overrides=None, names=None, max_steps: int = 4,
             progress=None, workers: int | None = None, segment_s: float | None = None) -> Diagnosis:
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
        Processes for the candidate fits (default: the CPUs available).
    segment_s : float, optional
        Welch segment length [s] (see :func:`peterfmu.compare.welch_segment`).
    """
    say = progress or (lambda s: None)
    workers = default_workers() if workers is None else workers
    cands = [candidate(n, model) for n in names] if names else candidates(model)  # bad names fail first
    pb = Problem(measurement, model, overrides, segment_s=segment_s)
    conv = "paper_eq1" if pb.values(()).values["paper_eq1"] else "consistent"
    base_fit = pb.fit((), ())
    base_cmp = pb.evaluate(base_fit)
    baseline = Step("baseline", base_cmp.error, {}, base_fit.loglike)
    say(f"baseline: error {baseline.error:.4g}")
    singles = []
    jobs = [(c.effects, c.fit, None, None) for c in cands]
    base_missing = [u["frequency_hz"] for u in base_cmp.unexplained()]
    seconds = {}  # each candidate's first fit: the cost estimate of its later ones
    # (first fits: the more parameters, the longer the search)
    done = _map_fits(pb, jobs, workers, cost=[len(c.fit) for c in cands], ref=base_fit.loglike)
    for c, (fit, err, secs, missing) in zip(cands, done):
        seconds[c.name] = secs
        if fit.loglike < base_fit.loglike:  # the search ended below the baseline: the candidate is off
            fit, err, missing = _no_worse(fit, base_fit, c), baseline.error, base_missing
        singles.append((c, fit, Step(c.name, err, _fitted(fit, c.fit), fit.loglike,
                                     lr=2 * (fit.loglike - base_fit.loglike),
                                     threshold=threshold(len(c.fit), len(cands)), unexplained=missing)))
        say(f"  {c.name}: error {err:.4g}, LR {singles[-1][2].lr:.4g} ({secs:.1f} s)")
    singles = prefer(sorted(singles, key=lambda t: t[2].error))
    selected, comparisons = [], [base_cmp]
    current, chosen = base_fit, []
    # later steps try every candidate not yet selected: an effect may pay only once another is in
    # (a readout mixing of a line the model cannot make yet)
    remaining = list(singles)
    for step in range(max_steps):
        if not remaining:
            break
        if step == 0:
            trials = [(c, fit, st.error) for c, fit, st in remaining]
        else:
            # each refit starts from the candidate's own fit alone (effects have mostly been
            # separable: on the bundled story the lever coupling's optimum after the anisotropy
            # is its own to 1e-4) and from the grid's best point for the line positions; the
            # likelihood no longer ranks grid points those cannot choose among (up to 60 cold fits)
            jobs = [(tuple(dict.fromkeys(current.effects + c.effects)), c.fit, current.parameters,
                     _near(fit, c.fit)) for c, fit, _ in remaining]
            trials = []
            cost = [seconds.get(c.name, 0.0) for c, _, _ in remaining]
            done = _map_fits(pb, jobs, workers, cost=cost, ref=current.loglike)
            for (c, _, _), (fit, err, *_) in zip(remaining, done):
                if not fit.loglike >= current.loglike:
                    fit, err = _no_worse(fit, current, c), comparisons[-1].error
                trials.append((c, fit, err))
        # the best is the one with the lowest error (the documented score, over every bin); its
        # likelihood ratio must then pay for its parameters
        c, fit, fit_error = prefer(sorted(trials, key=lambda t: (t[2], -t[1].loglike)))[0]
        # the nuisance problem has local optima: before a likelihood ratio, give the reference model
        # the winner's nuisance as a start too (otherwise an effect at its defaults could "win")
        ll, nf = pb.profile(current.effects, current.parameters, start=fit.nuisance)
        if ll > current.loglike:
            current = Fit(current.effects, current.parameters, ll, nf, current.n_fitted)
            if step == 0:
                baseline.loglike = ll
        lr = 2 * (fit.loglike - current.loglike)
        thr = threshold(len(c.fit), len(remaining))
        say(f"step {step + 1}: best {c.name}, LR {lr:.4g} (threshold {thr:.3g})")
        if not lr > thr:
            break
        # polish all selected parameters together on the full likelihood: the next step's likelihood
        # ratio must not be paid by an effect making up for this one's search error
        fit = pb.polish(fit, tuple(dict.fromkeys(n for cc in chosen + [c] for n in cc.fit)), error=fit_error)
        cmp = pb.evaluate(fit)
        chosen.append(c)
        note = ""
        tied = [t[0].name for t in trials if t[0] is not c and t[1].loglike > fit.loglike - 1.0
                and t[2] < cmp.error + 0.01]
        if tied:
            note = "indistinguishable here from " + ", ".join(tied) + (f": {c.degeneracy}" if c.degeneracy else "")
        selected.append(Step(c.name, cmp.error, _fitted(fit, [n for cc in chosen for n in cc.fit]), fit.loglike,
                             lr, thr, note))
        comparisons.append(cmp)
        current = fit
        remaining = [t for t in remaining if t[0] is not c]
    final = comparisons[-1]
    modes_hz = [m["frequency_hz"] for m in final.modes]
    unexplained = []
    for u in final.unexplained():
        u["hint"] = hint(u["frequency_hz"], u["channels"], modes_hz, final, model, pb.spectra.fs)
        unexplained.append(u)
    return Diagnosis(model, conv, baseline, [t[2] for t in singles], selected, unexplained, comparisons, pb)


def format_diagnosis(d: Diagnosis) -> str:
    """The readable table printed without ``--json``."""
    out = [f"model: {d.model} ({d.convention}); record: {d.problem.m.path}, {d.problem.m.duration:g} s at "
           f"{d.problem.m.fs:g} Hz, channels {', '.join(d.problem.channels)}",
           f"Welch: {d.problem.spectra.nseg} segments of {d.problem.spectra.nperseg / d.problem.m.fs:g} s "
           f"(resolution {d.problem.spectra.df:.3g} Hz)", "",
           f"baseline error {d.baseline.error:.4g}   (about 1: the model explains the record to its noise)", "",
           "candidates alone, best first:",
           f"  {'name':<20}{'error':>10}{'LR':>12}{'needs':>9}  {'still unexplained [Hz]':<24}fitted"]
    for c in d.candidates:
        par = ", ".join(f"{k}={v:.5g}" for k, v in c.parameters.items())
        miss = " ".join(f"{f:.4g}" for f in c.unexplained) or "-"
        out.append(f"  {c.name:<20}{c.error:>10.4g}{c.lr:>12.4g}{c.threshold:>9.3g}  {miss:<24}{par}")
    out += ["", "forward selection:"]
    if not d.selected:
        out.append("  nothing selected: no candidate pays for its parameters")
    prev = d.baseline.error
    for s in d.selected:
        par = ", ".join(f"{k}={v:.5g}" for k, v in s.parameters.items())
        out.append(f"  + {s.name:<18} error {prev:.4g} -> {s.error:.4g}  (LR {s.lr:.4g} > {s.threshold:.3g})  {par}")
        if s.note:
            out.append(f"      {s.note}")
        prev = s.error
    out += ["", "unexplained lines:" if d.unexplained else "unexplained lines: none"]
    for u in d.unexplained:
        out.append(f"  {u['frequency_hz']:.6g} Hz in {', '.join(u['channels'])}: {u['hint']}")
    return "\n".join(out)
