"""``peterfmu fit``: estimates, standard errors and correlations on the exact likelihood.

The estimates maximise the exact Gaussian likelihood of the record (:mod:`peterfmu.kalman`) over
the chosen parameters and the noise levels (:mod:`peterfmu.exact`); the standard errors come from
the observed information (the negative Hessian of log L at the maximum, every noise level
included), with the sandwich ones beside them; the innovations' whiteness per channel says where a
fitted model still fails.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .candidates import candidate
from .effects import resolve
from .exact import FitError, NoiseSpec, Problem, one_blas_thread
from .parameters import ParameterError
from .residuals import compare_fit


@dataclass
class FitResult:
    """Fitted parameters of one model on one record.

    Attributes
    ----------
    values, errors, sandwich : dict
        Estimate and 1-sigma standard errors (observed information; sandwich) per parameter [its
        unit]; NaN for a parameter held at a bound or one the record does not constrain.
    correlation : ndarray, shape (k, k)
        Correlation matrix (observed information) in the order of ``names``.
    names : tuple of str
    loglike, error : float
        Maximised log-likelihood and the error (:mod:`peterfmu.residuals`).
    effects : tuple of str
    levels : dict
        Fitted noise levels (ASDs).
    whiteness : dict
        Per channel, the innovations' Ljung-Box statistic, p-value and variance.
    held, unconstrained : tuple of str
        Parameters at a bound of their range; parameters the record does not constrain.
    flat : dict
        Where the information is not definite, the combination log L is flat along to first
        order, {name: change per unit of the first} (:attr:`peterfmu.exact.Covariance.flat`).
    """

    values: dict
    errors: dict
    correlation: np.ndarray
    names: tuple
    loglike: float
    error: float
    effects: tuple
    sandwich: dict = field(default_factory=dict)
    levels: dict = field(default_factory=dict)
    whiteness: dict = field(default_factory=dict)
    held: tuple = ()
    unconstrained: tuple = ()
    flat: dict = field(default_factory=dict)
    comparison: object = field(default=None, repr=False)
    """The fitted model against its record (:class:`peterfmu.residuals.Comparison`)."""

    def as_json(self) -> dict:
        return {"effects": list(self.effects), "error": self.error, "loglike": self.loglike,
                "parameters": {n: {"value": self.values[n], "sigma": _finite(self.errors[n]),
                                   "sigma_sandwich": _finite(self.sandwich.get(n, np.nan))} for n in self.names},
                "correlation": {"names": list(self.names),
                                "matrix": [[_finite(c) for c in row] for row in self.correlation.tolist()]},
                "noise": self.levels, "whiteness": self.whiteness,
                "held_at_bound": list(self.held), "unconstrained": list(self.unconstrained),
                "flat_direction": dict(self.flat)}


def _finite(v):
    """JSON has no NaN or inf: a sigma that does not exist is null."""
    return float(v) if np.isfinite(v) else None


@one_blas_thread
def fit(measurement, effects=(), params=(), model="single", overrides=None, noise: NoiseSpec | None = None,
        workers=None, problem: Problem | None = None) -> FitResult:
    """Fit the effects' parameters (and the re-estimated ``params``) to ``measurement``: from every
    start of the parameters (:meth:`peterfmu.exact.Problem.starts`) with each of the record's two
    spectral noise starts, and along a diagnosis' route (the noise first, then the parameters with
    it held, then everything), the best kept (:meth:`peterfmu.exact.Problem.fit_everything`: the
    noise of a model that lacks a line has several optima).

    Parameters
    ----------
    measurement : Measurement
    effects : sequence of str
        Effects in the model; their fit parameters are estimated.
    params : sequence of str
        Table parameters re-estimated as well (e.g. ``kappa_t``).
    model : {"single", "double"}
    overrides : dict, optional
        Fixed values (``--set``): also the start of the fitted ones.
    noise : NoiseSpec, optional
        Readout-noise states (default: white and an offset per channel).
    """
    effects = tuple(effects)
    names = tuple(dict.fromkeys([n for e in resolve(effects) for n in e.fit_names()] + list(params)))
    for n in params:
        candidate(n, model)  # a named parameter must be one the diagnosis can re-estimate
    if not names:
        raise ParameterError("nothing to fit: allowed --effect NAME (an effect with parameters) or --param NAME")
    pb = problem or Problem(measurement, model, overrides, noise, threads=workers)
    best = pb.fit_everything(effects, names)
    if best is None:
        raise FitError(f"no valid model at any start of the fit of {', '.join(names)}")
    cov = pb.covariance(best)
    cmp = compare_fit(pb, best)
    corr = cov.correlation(list(names))
    sig = {n: cov.sigma(n) for n in names}
    sw = {n: cov.sigma(n, "sandwich") for n in names}
    for n in cov.unconstrained:
        sig[n] = sw[n] = float("nan")
    return FitResult({n: float(best.parameters[n]) for n in names}, sig, corr, names, best.loglike, cmp.error, effects,
                     sw, dict(best.levels), cmp.whiteness, cov.held, cov.unconstrained, cov.flat, cmp)
