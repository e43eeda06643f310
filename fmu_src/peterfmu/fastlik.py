"""The Whittle likelihood's loop over bins (``native/whittle.c``) and the modes' line shapes
(``native/kernels.c``) in C, compiled with gcc on first use and loaded with ctypes;
:mod:`peterfmu.likelihood` and :mod:`peterfmu.spectral` fall back to numpy where that fails.

Why: a line-core nuisance fit works on ~100 bins of 6 x 6 matrices, where numpy's per-call cost,
not arithmetic, set the time (~30 ms a fit, thousands of fits per diagnosis). The library is cached
under ``$PETERFMU_CACHE`` (default ``$XDG_CACHE_HOME/peterfmu`` or ``~/.cache/peterfmu``), keyed
by the sources' hash and gcc's flags. ``PETERFMU_NATIVE=0`` turns it off (the numpy path is the reference the
tests compare it with).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

SOURCES = tuple(Path(__file__).resolve().parent / "native" / n for n in ("whittle.c", "kernels.c", "kalman.c"))
_LIB = {}
FLAGS = ("-shared", "-fPIC", "-O3", "-std=c99", "-fno-math-errno", "-fcx-limited-range")
"""gcc's flags (``-O3`` vectorizes the loops over the lanes of bins; ``-fno-math-errno`` lets it
take the square roots of a lane block at once; ``-fcx-limited-range``: kernels.c's complex products
and quotients by the textbook formulas, without C99's rescue of infinities and NaN, a call each;
its values stay far from overflow)."""


def _cache_dir() -> Path:
    root = os.environ.get("PETERFMU_CACHE")
    if not root:
        root = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "peterfmu")
    return Path(root)


def _compile() -> ctypes.CDLL | None:
    try:
        tag = hashlib.sha256(b"".join(p.read_bytes() for p in SOURCES) + " ".join(FLAGS).encode()).hexdigest()[:16]
    except OSError:  # an install without the C sources
        return None
    for d in (_cache_dir(), Path(tempfile.gettempdir()) / "peterfmu-cache"):
        lib = d / f"whittle-{tag}.so"
        tmp = None
        try:
            if not lib.exists():
                d.mkdir(parents=True, exist_ok=True)
                fd, tmp = tempfile.mkstemp(suffix=".so", dir=d)
                os.close(fd)
                subprocess.run(["gcc", *FLAGS, "-o", tmp, *map(str, SOURCES), "-lm"],
                               check=True, capture_output=True, timeout=120)
                os.replace(tmp, lib)  # atomic: parallel first uses (pytest, workers) each write their own
                tmp = None
            return ctypes.CDLL(str(lib))
        except (OSError, subprocess.SubprocessError):
            continue
        finally:
            if tmp is not None and os.path.exists(tmp):
                os.remove(tmp)
    return None


def _library():
    """The compiled library, or None (no gcc, or ``PETERFMU_NATIVE=0``)."""
    if os.environ.get("PETERFMU_NATIVE", "1") == "0":
        return None
    if "lib" not in _LIB:
        _LIB["lib"] = _compile()
    return _LIB["lib"]


_INT, _PTR, _DOUBLE = ctypes.c_int, ctypes.c_void_p, ctypes.c_double
_SIGNATURES = {  # the C functions' result and argument types
    "pf_whittle": (_INT, [_INT] * 3 + [_PTR] + [_INT] + [_PTR] * 3 + [_INT] + [_PTR] * 4 + [_INT] * 2 + [_PTR] * 7),
    "pf_kernels": (None, [_INT] * 2 + [_PTR] * 2 + [_INT] + [_PTR] * 8),
    "pf_coefficients": (_INT, [_INT] * 3 + [_PTR] * 2 + [_DOUBLE] + [_PTR] * 4),
    "pf_kalman": (_INT, [_INT] * 5 + [_PTR] * 9 + [_DOUBLE] * 2 + [_PTR] * 5),
}


def _bind(name: str):
    """The library's C function ``name`` with its signature (:data:`_SIGNATURES`, set once), or
    None where the library is not available."""
    lib = _library()
    if lib is None:
        return None
    if name not in _LIB:
        f = getattr(lib, name)
        f.restype, f.argtypes = _SIGNATURES[name]
        _LIB[name] = f
    return _LIB[name]


def native():
    """The C function ``pf_whittle``, or None (no gcc, or ``PETERFMU_NATIVE=0``)."""
    return _bind("pf_whittle")


def kalman():
    """The C function ``pf_kalman`` (the exact likelihood's loop, :func:`peterfmu.kalman.loglike`), or
    None (no gcc, or ``PETERFMU_NATIVE=0``)."""
    return _bind("pf_kalman")


def kernels(mu, b, L: int):
    """The eight arrays of :class:`peterfmu.spectral.Kernels` (in its field order) of the poles ``mu``
    (nb, m) at the bins ``b`` (nb,) of segments of ``L`` samples, from ``native/kernels.c``; None
    where the library is not available."""
    f = _bind("pf_kernels")
    if f is None:
        return None
    mu = np.ascontiguousarray(mu, complex)
    b = np.ascontiguousarray(b, float)
    nb, m = mu.shape
    out = [np.empty((nb, m)) for _ in range(4)] + [np.empty((nb, m), complex) for _ in range(4)]
    f(nb, m, mu.ctypes.data, b.ctypes.data, int(L), *(a.ctypes.data for a in out))
    return out


def coefficients(nm: int, nc: int, members, x, kappa, wp: float, order=None):
    """The values' coefficients of M's entries (complex, 8 nm + nc + 16 npair) for the nuisance
    vector ``x`` (:meth:`peterfmu.likelihood.NuisanceFit.vector`) of a model with ``nm`` modes
    (``kappa``), ``nc`` channels and the paired modes ``members`` (intc); with ``order`` (intc) also
    those of dM/dx_k's, ordered (``native/whittle.c``, ``pf_coefficients``). For the native
    likelihood only: the library must be available (:func:`native`)."""
    f = _bind("pf_coefficients")
    npair = len(members) // 2
    x = np.ascontiguousarray(x, float)
    kappa = np.ascontiguousarray(kappa, complex)
    mcoef = np.empty(8 * nm + nc + 16 * npair, complex)
    dcoef = None if order is None else np.empty(len(order), complex)
    status = f(nm, nc, npair, x.ctypes.data, kappa.ctypes.data, wp, members.ctypes.data,
               None if order is None else order.ctypes.data, mcoef.ctypes.data,
               None if dcoef is None else dcoef.ctypes.data)
    if status != 0:
        raise np.linalg.LinAlgError("too many channels or modes for the native likelihood")
    return mcoef, dcoef


class Arrays:
    """Arrays handed to C over and over (a model's basis and entry indices, a record's Welch
    matrices), converted and their addresses taken once."""

    def __init__(self, **arrays):
        for name, (a, dtype) in arrays.items():
            a = np.ascontiguousarray(a, dtype)
            setattr(self, name, a)
            setattr(self, name + "_ptr", a.ctypes.data)


def whittle_terms(basis: Arrays, table: Arrays, mcoef, P: Arrays, dcoef=None, index: Arrays = None, npar=0):
    """Per-bin log det S + tr(S^-1 P) (nb,) for S = V M V^H: ``basis`` holds ``V`` and the rows
    ``mr``, columns ``mc`` and kernel-table columns ``mk`` of M's entries, whose values are
    ``mcoef`` (complex, one per entry) times those columns of ``table.kt`` (nb, nk); ``P``: the
    Welch matrices ``P``. With ``dcoef`` at ``index`` (``dk``, ``dr``, ``dc``, ``dkk``; sorted by dk,
    then dc) also the K_k as real vectors (npar, nb * nc^2) and I - Q likewise (nb * nc^2,) (see
    ``whittle.c``). Raises numpy.linalg.LinAlgError where an S is not positive definite."""
    f = native()
    nb, nc = P.P.shape[0], P.P.shape[1]
    mcoef = np.ascontiguousarray(mcoef, complex)
    terms = np.empty(nb)
    nd = 0
    kr = q = None
    if dcoef is not None:
        dcoef = np.ascontiguousarray(dcoef, complex)
        nd = len(index.dk)
        kr = np.empty((npar, nb * nc * nc))
        q = np.empty(nb * nc * nc)
    status = f(nb, nc, basis.V.shape[1], basis.V_ptr, len(basis.mr), basis.mr_ptr, basis.mc_ptr, table.kt_ptr,
               table.kt.shape[1], basis.mk_ptr, mcoef.ctypes.data, P.P_ptr, terms.ctypes.data, nd, npar,
               *((index.dk_ptr, index.dr_ptr, index.dc_ptr, index.dkk_ptr, dcoef.ctypes.data, kr.ctypes.data,
                  q.ctypes.data) if nd else (None,) * 7))
    if status != 0:
        raise np.linalg.LinAlgError(f"expected Welch matrix not positive definite at bin {status - 1}"
                                    if status > 0 else "too many channels or modes for the native likelihood")
    return terms, kr, q
