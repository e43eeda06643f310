"""Reading pendulum measurements (CSV or HDF5) and refusing bad data by name.

File contract (DEVELOPERS.md): a header row, a column ``time`` [s], then any subset of the TM
observables ``x, y, z`` [m] and ``theta, eta, phi`` [rad] (a channel may be missing: PETER lost
theta). HDF5: either one 1-D dataset per channel plus ``time`` at the file's root (or in the group
named by ``group``), or one 2-D dataset ``table`` whose attribute ``columns`` names its columns.

What is checked, and what happens:

* unknown or duplicate column names, no ``time``, no observable: :class:`DataError`;
* time not strictly increasing, or not uniform (a step off the median by more than ``1e-6`` of
  it): :class:`DataError` naming the first bad sample;
* NaN samples (a written NaN or an empty CSV cell): with ``gaps="segment"`` (default) the record is
  split into the stretches where every channel is finite, and the split is reported in
  :attr:`Measurement.notes`; with ``gaps="refuse"``, :class:`DataError`;
* an infinite sample, a channel with no finite sample or one that never changes (no noise, no
  likelihood), a longest stretch without gaps under :data:`MIN_SAMPLES`: :class:`DataError`;
* a file that is not text (CSV) or not HDF5, a CSV row with too few or too many cells, an HDF5
  member that is a group, not 1-D, or not of real numbers: :class:`DataError`;
* a channel whose size says the wrong unit (a translation beyond 0.05 m: a TM in its sensor has
  millimetres of room, so the file is probably in mm or um; an angle beyond 1 rad: degrees?):
  :class:`DataError`;
* a record too short for the lines asked for: :func:`check_resolution`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .model import OUTPUT_UNITS, OUTPUTS

MAX_TRANSLATION = 0.05
"""Largest |x|, |y|, |z| [m] accepted: the TM's sensor housing leaves it millimetres of room."""
MAX_ANGLE = 1.0
"""Largest |theta|, |eta|, |phi| [rad] accepted (a larger one is most likely in degrees)."""
UNIFORM_RTOL = 1e-6
SLOW_STEP = 10.0
"""A time step [s] from which the reader notes that the time column must be in seconds (a file
written in ms reads as a record sampled a thousand times too slowly)."""
MIN_SAMPLES = 128
"""Fewest samples in the longest stretch without gaps: the Welch spectra the fits start from (8
segments) need segments of 16 or more."""


class DataError(ValueError):
    """A measurement file that cannot be used as it is (the message says what and where)."""


@dataclass
class Measurement:
    """A uniformly sampled record of some TM observables.

    Attributes
    ----------
    path : str
        Where it was read from.
    fs : float
        Sample rate [Hz].
    t0 : float
        Time of the first sample [s].
    channels : dict of str to ndarray
        Observable name -> samples [m or rad], in the order of :data:`peterfmu.model.OUTPUTS`.
    segments : list of (int, int)
        Index ranges [start, stop) where every channel is finite (one range without gaps).
    notes : list of str
        What was done to the data (e.g. the gaps segmented), for the report.
    """

    path: str
    fs: float
    t0: float
    channels: dict
    segments: list
    notes: list = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(next(iter(self.channels.values())))

    @property
    def duration(self) -> float:
        """Record length [s]."""
        return self.n / self.fs

    def array(self) -> np.ndarray:
        """Samples as (N, channels) in :attr:`channels` order."""
        return np.column_stack(list(self.channels.values()))


def _validate(path, names, time, columns, gaps):
    if gaps not in ("segment", "refuse"):
        raise DataError(f"gaps = {gaps!r}: allowed 'segment' or 'refuse'")
    seen = set()
    for name in names:
        if name in seen:
            raise DataError(f"{path}: column {name!r} appears twice")
        seen.add(name)
        if name != "time" and name not in OUTPUTS:
            raise DataError(f"{path}: column {name!r} is unknown: allowed time, " + ", ".join(OUTPUTS))
    if "time" not in seen:
        raise DataError(f"{path}: no column 'time' [s]: allowed columns time, " + ", ".join(OUTPUTS))
    if not any(n in OUTPUTS for n in names):
        raise DataError(f"{path}: no observable column: allowed " + ", ".join(OUTPUTS))
    time = np.asarray(time, dtype=float)
    if len(time) < 2:
        raise DataError(f"{path}: {len(time)} sample(s): a record needs at least 2")
    if not np.all(np.isfinite(time)):
        k = int(np.argmax(~np.isfinite(time)))
        raise DataError(f"{path}: time[{k}] = {float(time[k])!r}: allowed finite times (a gap in a channel is a NaN sample, "
                        "not a NaN time)")
    dt = np.diff(time)
    if np.any(dt <= 0):
        k = int(np.argmax(dt <= 0))
        raise DataError(f"{path}: time is not increasing at sample {k + 1}: t = {float(time[k])!r} then {float(time[k + 1])!r} s")
    step = float(np.median(dt))
    off = np.abs(dt - step) > UNIFORM_RTOL * step
    if np.any(off):
        k = int(np.argmax(off))
        raise DataError(f"{path}: time is not uniform at sample {k + 1}: step {float(dt[k])!r} s where the record's is "
                        f"{step!r} s (allowed within {UNIFORM_RTOL:g} of it; resample the record first)")
    ordered = {}
    for name, unit in zip(OUTPUTS, OUTPUT_UNITS):
        if name not in columns:
            continue
        v = np.asarray(columns[name], dtype=float)
        if v.shape != time.shape:
            raise DataError(f"{path}: channel {name} of shape {v.shape} beside time of shape {time.shape}: allowed one "
                            "value per sample")
        inf = np.isinf(v)
        if inf.any():
            k = int(np.argmax(inf))
            raise DataError(f"{path}: channel {name} has {int(inf.sum())} infinite sample(s), the first at t = "
                            f"{float(time[k])!r} s: allowed finite values (a gap is NaN or an empty cell)")
        finite = v[np.isfinite(v)]
        if not finite.size:
            raise DataError(f"{path}: channel {name} has no finite sample: allowed a channel with data (or drop its "
                            "column)")
        if np.all(finite == finite[0]):
            raise DataError(f"{path}: channel {name} is {float(finite[0])!r} throughout: a channel without noise has no "
                            "likelihood; allowed a channel that varies (or drop its column)")
        limit = MAX_TRANSLATION if unit == "m" else MAX_ANGLE
        if finite.size and np.max(np.abs(finite)) > limit:
            guess = "mm or um" if unit == "m" else "degrees"
            raise DataError(f"{path}: channel {name} reaches {np.max(np.abs(finite)):.4g}, beyond {limit:g} {unit}: "
                            f"the file looks like it is in {guess}; allowed {name} in {unit}")
        ordered[name] = v
    ok = np.all(np.isfinite(np.column_stack(list(ordered.values()))), axis=1)
    notes = []
    if step >= SLOW_STEP:
        notes.append(f"time step {step:g} s ({1 / step:.3g} Hz): the record is read in seconds; if its time column "
                     "is in ms, convert it to s")
    if ok.all():
        segments = [(0, len(time))]
    else:
        bad = int((~ok).sum())
        if gaps == "refuse":
            k = int(np.argmax(~ok))
            raise DataError(f"{path}: {bad} sample(s) with NaN, the first at t = {float(time[k])!r} s (gaps='refuse'; "
                            "gaps='segment' analyses the stretches between them)")
        edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
        segments = [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]
        notes.append(f"{bad} sample(s) with NaN: the record is split into {len(segments)} segment(s) of "
                     + ", ".join(f"{(b - a) * step:g} s" for a, b in segments))
    longest = max(b - a for a, b in segments)
    if longest < MIN_SAMPLES:
        raise DataError(f"{path}: the longest stretch without gaps has {longest} samples: allowed at least "
                        f"{MIN_SAMPLES} (the spectra the fits start from need 8 segments of 16 or more)")
    return Measurement(str(path), 1.0 / step, float(time[0]), ordered, segments, notes)


def read_csv(path, gaps: str = "segment") -> Measurement:
    """Read a CSV measurement (see the module docstring for the contract and the checks)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"measurement file {str(path)!r} does not exist")
    try:
        with open(path, encoding="utf-8") as f:
            header = f.readline().strip()
        names = [n.strip().strip('"') for n in header.split(",")]
        data = _read_numbers(path, len(names))
    except UnicodeDecodeError as err:
        raise DataError(f"{path}: not a text file (byte {err.start} is not UTF-8): allowed a CSV table of numbers") \
            from None
    if data.shape[1] != len(names):
        raise DataError(f"{path}: {data.shape[1]} columns of numbers under {len(names)} names")
    columns = {n: data[:, i] for i, n in enumerate(names)}
    return _validate(path, names, columns.get("time", []), columns, gaps)


def _short_row(path: Path, ncols: int):
    """The first data row (1-based, header 0) without ``ncols`` cells, or None."""
    k = 0
    with open(path, "rb") as f:
        f.readline()
        for line in f:
            if not line.strip():
                continue
            k += 1
            if line.count(b",") != ncols - 1:
                return k, line.count(b",") + 1
    return None


def _read_numbers(path: Path, ncols: int) -> np.ndarray:
    """The numbers under the header: pandas' C parser when pandas is there (ten times numpy's on a
    1-day record, see ``peterfmu bench``), ``numpy.loadtxt`` otherwise. An empty cell is a NaN (a
    gap) like a written "nan"; a row with too few cells (pandas pads it with NaN) is refused."""
    try:
        import pandas as pd
    except ImportError:
        pd = None
    if pd is not None:
        try:
            data = pd.read_csv(path, header=None, skiprows=1, dtype=float, engine="c", on_bad_lines="error",
                               skip_blank_lines=True).to_numpy()
        except (ValueError, pd.errors.ParserError, pd.errors.EmptyDataError):
            data = None  # the strict reader below says what is wrong
        if data is not None and data.ndim == 2 and data.shape[1] == ncols:
            if not np.isnan(data).any():
                return data
            bad = _short_row(path, ncols)
            if bad is None:
                return data
            raise DataError(f"{path}: row {bad[0]} has {bad[1]} cells under {ncols} names: allowed one cell per "
                            "column (an empty cell is a gap)")
    try:
        return np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as err:
        raise DataError(f"{path}: not a table of numbers under the header ({err})") from None


def read_hdf5(path, group: str = "/", gaps: str = "segment") -> Measurement:
    """Read an HDF5 measurement: datasets ``time``, ``x`` ... at ``group``, or a 2-D ``table``
    with an attribute ``columns``."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise DataError(f"measurement file {str(path)!r} does not exist")
    try:
        return _read_hdf5(h5py, path, group, gaps)
    except DataError:
        raise
    except (OSError, RuntimeError, KeyError, TypeError, ValueError) as err:  # h5py's errors on a damaged file
        raise DataError(f"{path}: not a readable HDF5 measurement ({err})") from None


def _dataset(h5py, path, g, name, ndim):
    d = g[name]
    if not isinstance(d, h5py.Dataset):
        raise DataError(f"{path}: {name!r} is a group: allowed a dataset")
    if d.dtype.kind not in "fiu":
        raise DataError(f"{path}: dataset {name!r} holds {d.dtype}: allowed real numbers")
    if d.ndim != ndim:
        raise DataError(f"{path}: dataset {name!r} has shape {d.shape}: allowed {ndim}-D"
                        + (" (one value per sample)" if ndim == 1 else " (samples x columns)"))
    return np.asarray(d, dtype=float)


def _read_hdf5(h5py, path, group, gaps):
    with h5py.File(path, "r") as f:
        if group not in f:
            raise DataError(f"{path}: no group {group!r}")
        g = f[group]
        if "table" in g:
            cols = g["table"].attrs.get("columns")
            if cols is None:
                raise DataError(f"{path}: dataset 'table' has no attribute 'columns' naming its columns")
            names = [c.decode() if isinstance(c, bytes) else str(c) for c in np.atleast_1d(cols)]
            table = _dataset(h5py, path, g, "table", 2)
            if table.shape[1] != len(names):
                raise DataError(f"{path}: 'table' of shape {table.shape} under {len(names)} column names")
            columns = {n: table[:, i] for i, n in enumerate(names)}
        else:
            names = list(g.keys())
            columns = {n: _dataset(h5py, path, g, n, 1) for n in names}
            lengths = {n: len(v) for n, v in columns.items()}
            if len(set(lengths.values())) > 1:
                raise DataError(f"{path}: datasets of different lengths {lengths}")
    return _validate(path, names, columns.get("time", []), columns, gaps)


def read_measurement(path, gaps: str = "segment") -> Measurement:
    """CSV or HDF5 by the file's suffix (.csv; .h5, .hdf5)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".csv":
        return read_csv(path, gaps)
    if suffix in (".h5", ".hdf5"):
        return read_hdf5(path, gaps=gaps)
    raise DataError(f"measurement file {str(path)!r}: unknown format {suffix!r}: allowed .csv, .h5, .hdf5")


def check_resolution(m: Measurement, frequencies_hz, min_cycles: float = 10.0, min_separation_bins: float = 2.0):
    """Refuse a record that cannot resolve ``frequencies_hz``: the longest segment must hold
    ``min_cycles`` of the slowest line, Nyquist must lie above the fastest, and the closest pair
    must lie ``min_separation_bins`` resolution bins (1/T) apart."""
    f = np.sort(np.asarray(frequencies_hz, dtype=float))
    longest = max(b - a for a, b in m.segments) / m.fs
    if f[0] * longest < min_cycles:
        raise DataError(f"{m.path}: the longest stretch, {longest:g} s, holds {f[0] * longest:.3g} cycles of the "
                        f"{f[0]:g} Hz line: allowed at least {min_cycles:g} (a record of {min_cycles / f[0]:g} s)")
    if f[-1] >= m.fs / 2:
        raise DataError(f"{m.path}: the {f[-1]:g} Hz line is above Nyquist ({m.fs / 2:g} Hz at {m.fs:g} Hz): "
                        f"allowed a sample rate above {2 * f[-1]:g} Hz")
    if len(f) > 1:
        k = int(np.argmin(np.diff(f)))
        sep = (f[k + 1] - f[k]) * longest
        if sep < min_separation_bins:
            raise DataError(f"{m.path}: lines {f[k]:g} and {f[k + 1]:g} Hz are {sep:.3g} resolution bins apart in "
                            f"{longest:g} s: allowed at least {min_separation_bins:g} (a record of "
                            f"{min_separation_bins / (f[k + 1] - f[k]):g} s)")
