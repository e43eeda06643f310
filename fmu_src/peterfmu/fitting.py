"""Fit with uncertainties (issue #5, ``peterfmu fit``): estimates, standard errors, correlations.

The standard errors are the inverse curvature of the profile log-likelihood (nuisance parameters
maximised out) at its maximum, by central differences with steps of about one standard error
(the observed Fisher information of the Whittle likelihood, :mod:`peterfmu.likelihood`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .compare import Problem, _step, candidate, curvature
from .effects import resolve
from .parameters import ParameterError


@dataclass
class FitResult:
    """Fitted parameters of one model on one record.

    Attributes
    ----------
    values, errors : dict
        Estimate and 1-sigma standard error per parameter [its unit]; the error is NaN for a
        parameter held at a bound and inf for one the record does not constrain (a flat profile).
    correlation : ndarray, shape (k, k)
        Correlation matrix in the order of ``names``.
    names : tuple of str
    loglike, error : float
        Maximised log-likelihood and the error (:mod:`peterfmu.compare`).
    effects : tuple of str
    """

    values: dict
    errors: dict
    correlation: np.ndarray
    names: tuple
    loglike: float
    error: float
    effects: tuple

    def as_json(self) -> dict:
        return {"effects": list(self.effects), "error": self.error, "loglike": self.loglike,
                "parameters": {n: {"value": self.values[n], "sigma": _finite(self.errors[n])} for n in self.names},
                "correlation": {"names": list(self.names),
                                "matrix": [[_finite(c) for c in row] for row in self.correlation.tolist()]}}


def _finite(v):
    """JSON has no NaN or inf: a parameter held at a bound (NaN) or not constrained by the record (inf)
    has sigma null."""
    return float(v) if np.isfinite(v) else None


def fit(measurement, effects=(), params=(), model="single", overrides=None, problem=None,
        segment_s=None) -> FitResult:
    """Fit the effects' parameters (and the re-estimated ``params``) to ``measurement``.

    Parameters
    ----------
    effects : sequence of str
        Effects in the model; their fit parameters are estimated.
    params : sequence of str
        Table parameters re-estimated as well (e.g. ``kappa_t``).
    segment_s : float, optional
        Welch segment length [s] (see :func:`peterfmu.compare.welch_segment`).
    """
    effects = tuple(effects)
    pb = problem or Problem(measurement, model, overrides, segment_s=segment_s)
    names = tuple(dict.fromkeys([n for e in resolve(effects) for n in e.fit_names()] + list(params)))
    for n in params:
        candidate(n, model)  # a named parameter must be one the diagnosis can re-estimate
    if not names:
        raise ParameterError("nothing to fit: allowed --effect NAME (an effect with parameters) or --param NAME")
    best = pb.polish(pb.fit(effects, names), names)
    x0 = np.array([best.parameters[n] for n in names])
    h0 = np.array([0.1 * _step(n, v, pb.bounds(effects, n)) for n, v in zip(names, x0)])

    def negll(x):
        try:
            return -pb.profile(effects, {**best.parameters, **dict(zip(names, x))}, start=best.nuisance)[0]
        except (ParameterError, np.linalg.LinAlgError):
            return np.inf

    # a parameter at a bound (a loss of zero) has no two-sided curvature: it is held there, and
    # gets no standard error (NaN), the others theirs at it held
    bounds = [pb.bounds(effects, n) for n in names]
    inner = np.array([lo + 2 * h < x < hi - 2 * h for x, h, (lo, hi) in zip(x0, h0, bounds)])
    k = len(names)
    cov = np.full((k, k), np.nan)
    if inner.any():
        def negll_inner(xi):
            x = x0.copy()
            x[inner] = xi
            return negll(x)

        # (the steps keep the fit's choice of modes that start stationary: Problem.frozen)
        with np.errstate(divide="ignore", invalid="ignore"), pb.frozen(best):  # a flat parameter's steps reach inf
            H = curvature(negll_inner, x0[inner], h0[inner])
        # a parameter the record does not constrain (a bounce loss with no bounce line: its profile
        # stays flat until the growing steps leave the bounds) has no curvature: sigma inf, and the
        # others get theirs with it held: their rows of H (each diagonal probe moves one parameter,
        # each cross term two) never involve it, only its own inf differences are dropped
        flat = ~(np.isfinite(np.diag(H)) & (np.diag(H) > 0))
        if flat.any():
            idx = np.flatnonzero(inner)
            cov[idx[flat], idx[flat]] = np.inf
            inner[idx[flat]] = False
            H = H[np.ix_(~flat, ~flat)]
        if inner.any():
            try:
                cov[np.ix_(inner, inner)] = np.linalg.inv(H)
            except np.linalg.LinAlgError:
                cov[np.ix_(inner, inner)] = np.inf
    sig = np.sqrt(np.abs(np.diag(cov)))
    with np.errstate(invalid="ignore"):
        corr = cov / np.outer(sig, sig)
    return FitResult({n: float(v) for n, v in zip(names, x0)}, {n: float(s) for n, s in zip(names, sig)},
                     corr, names, best.loglike, pb.evaluate(best).error, effects)
