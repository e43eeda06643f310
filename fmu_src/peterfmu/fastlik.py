"""The exact likelihood's loop over samples (``native/kalman.c``) in C, compiled with gcc on first
use and loaded with ctypes; :mod:`peterfmu.kalman` falls back to its numpy reference where that
fails.

The library is cached under ``$PETERFMU_CACHE`` (default ``$XDG_CACHE_HOME/peterfmu`` or
``~/.cache/peterfmu``), keyed by the sources' hash and gcc's flags. ``PETERFMU_NATIVE=0`` turns it
off (the numpy path is the reference the tests compare it with).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import tempfile
from pathlib import Path

SOURCES = (Path(__file__).resolve().parent / "native" / "kalman.c",)
HEADERS = (Path(__file__).resolve().parent / "native" / "pf_jacobi.h",)
"""Headers the sources include (in the cache key, not compiled; shared with the native FMUs)."""
_LIB = {}
FLAGS = ("-shared", "-fPIC", "-O3", "-std=c99", "-fno-math-errno", "-fno-tree-loop-distribute-patterns")
"""gcc's flags (no ``-march=native`` or fast-math: a shared cache must run anywhere, with the same
round-off on every machine)."""


def _cache_dir() -> Path:
    root = os.environ.get("PETERFMU_CACHE")
    if not root:
        root = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "peterfmu")
    return Path(root)


def _compile() -> ctypes.CDLL | None:
    try:
        tag = hashlib.sha256(b"".join(p.read_bytes() for p in SOURCES + HEADERS)
                             + " ".join(FLAGS).encode()).hexdigest()[:16]
    except OSError:  # an install without the C sources
        return None
    for d in (_cache_dir(), Path(tempfile.gettempdir()) / "peterfmu-cache"):
        lib = d / f"kalman-{tag}.so"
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
    "pf_kalman": (_INT, [_INT] * 5 + [_PTR] * 9 + [_DOUBLE] * 2 + [_PTR] * 7
                  + [_INT, _PTR, ctypes.c_long, _PTR, _PTR, _INT]),
    "pf_means": (_INT, [_INT] * 2 + [_PTR] * 2),
    "pf_adjoint": (_INT, [_INT] * 3 + [ctypes.c_long, _PTR, ctypes.c_long] + [_PTR] * 9),
    "pf_known_logdet": (_INT, [_INT] * 2 + [_PTR] * 5 + [_INT, _PTR, ctypes.c_long] + [_PTR] * 3),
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


def adjoint():
    """The C function ``pf_adjoint`` (the reverse sweep of :func:`peterfmu.kalman.gradient`), or None."""
    return _bind("pf_adjoint")


def known_logdet():
    """The C function ``pf_known_logdet`` (:func:`peterfmu.kalman.known_start_logdet`), or None."""
    return _bind("pf_known_logdet")


def means():
    """The C function ``pf_means`` (each channel's mean over its finite samples, the C loop's
    centre), or None."""
    return _bind("pf_means")


def kalman():
    """The C function ``pf_kalman`` (the exact likelihood's loop, :func:`peterfmu.kalman.loglike`), or
    None (no gcc, or ``PETERFMU_NATIVE=0``)."""
    return _bind("pf_kalman")
