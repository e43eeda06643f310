"""Running the built FMUs through fmpy only (no back door into the Python model)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .analysis import fit_sinusoids
from .model import OUTPUTS


def run_fmu(path, start_values=None, stop_time=1000.0, step=0.04, input=None):  # noqa: A002 (fmpy's name)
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


class LogCollector:
    """FMI callbacks that collect an FMU's log messages, alive for the whole process.

    fmpy's native logger proxy (``fmpy.logging.addLoggerProxy``) keeps the Python
    callback of the *last* callbacks it was given in one global. ``simulate_fmu(...,
    logger=f)`` builds that callback inside the call and releases it on return, so any
    FMU that logs afterwards in the same process (with fmpy's default callbacks too)
    calls freed memory and crashes. Use one long-lived collector instead.
    """

    _instance = None

    def __init__(self):
        from ctypes import byref
        from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                               fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
        from fmpy.fmi1 import calloc, free
        from fmpy.logging import addLoggerProxy

        self.messages: list[tuple[str, int, str]] = []
        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(self._log)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(byref(cb))
        self.callbacks = cb

    def _log(self, component, instance, status, category, message):
        self.messages.append((instance.decode(), int(status), message.decode()))

    @classmethod
    def get(cls) -> "LogCollector":
        """The process's collector (created once)."""
        if cls._instance is None:
            cls._instance = cls()
        return cls._instance


def slave(path, instance_name="instance", log: LogCollector | None = None):
    """An instantiated fmpy FMU2Slave of ``path`` and its value references by name.

    Pass a :class:`LogCollector` to receive the FMU's messages.
    """
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(path))
    s = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(path)),
                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName=instance_name)
    s.instantiate(callbacks=log.callbacks if log else None)
    return s, {v.name: v.valueReference for v in md.modelVariables}
