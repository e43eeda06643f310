"""Running the built FMUs through fmpy only (no back door into the Python model)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .analysis import fit_sinusoids
from .model import OUTPUTS


def run_fmu(path, start_values=None, stop_time=1000.0, step=0.04, input=None):
    """Simulate an FMU with fmpy; returns (t [s], outputs (N, 6) in the order x, y, z, theta, eta, phi)."""
    import fmpy

    res = fmpy.simulate_fmu(str(path), start_values=dict(start_values or {}), stop_time=stop_time,
                            output_interval=step, step_size=step, output=list(OUTPUTS), input=input,
                            validate=False)
    return res["time"], np.column_stack([res[o] for o in OUTPUTS])


@dataclass
class LineCheck:
    """Frequencies of a simulated record against the expected ones.

    Attributes
    ----------
    expected_hz, measured_hz, relative_error : ndarray
        Per line.
    relative_residual : float
        RMS of what the fitted lines leave unexplained, relative to the record's
        RMS. Near round-off it proves that the record is these lines and nothing
        else, so the measured frequencies are the data's own, whatever the seeds.
    """

    expected_hz: np.ndarray
    measured_hz: np.ndarray
    relative_error: np.ndarray
    relative_residual: float


def measure_lines(y, fs: float, expected_hz) -> LineCheck:
    """Fit as many undamped lines to the record as ``expected_hz`` has.

    The least-squares fit (:func:`~peterfmu.analysis.fit_sinusoids`, all
    channels jointly) starts from ``expected_hz``; the result is trusted only
    together with :attr:`LineCheck.relative_residual` (a line at a wrong
    frequency leaves a residual of the order of its amplitude).
    """
    expected = np.sort(np.asarray(expected_hz, dtype=float))
    fit = fit_sinusoids(y, fs, expected)
    return LineCheck(expected, fit.frequencies_hz, fit.frequencies_hz / expected - 1,
                     fit.residual_rms / fit.signal_rms)
