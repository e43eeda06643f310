"""Exact zero-order-hold stepping of ``x' = A x + B u``.

For an input held constant over a step h the state after the step is exactly

    x(t + h) = Phi(h) x(t) + Gamma(h) u,   Phi = e^{A h},  Gamma = int_0^h e^{A s} ds B,

both read off one matrix exponential of the augmented matrix [[A, B], [0, 0]] h
(Van Loan 1978). No ODE solver and no tolerance is involved: a run with 1 s
steps and one with 0.04 s steps agree to round-off at common times.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import expm

STEP_DIGITS = 9
"""Significant digits of a step size that make its cache key. Hosts pass
``h = t_next - t``, whose round-off grows with t (about 1.5e-9 of a 0.04 s step
after three days); it must not trigger a new expm on every step. The matrices
are computed for the first step seen with that key, so the error stays at the
host's own round-off."""


def _phi1(z):
    """(e^z - 1) / z for complex z, accurate near 0 (its Taylor series where |z| < 0.5)."""
    z = np.asarray(z, complex)
    out = np.empty_like(z)
    small = np.abs(z) < 0.5
    zs = z[small]
    term = np.ones_like(zs)
    acc = np.ones_like(zs)
    for k in range(2, 20):
        term = term * zs / k
        acc = acc + term
    out[small] = acc
    zb = z[~small]
    out[~small] = np.expm1(zb) / zb
    return out


def balance(a: np.ndarray):
    """Diagonal similarity d (powers of 2, hence exact) balancing the row and column norms of ``a``
    (Parlett & Reinsch 1969, as LAPACK's dgebal without permutations); returns (d^-1 a d, d).

    The velocity rows of A carry omega^2 (~3e3 for the bounce), the position rows 1: unbalanced,
    the exponential of A h needs several squarings, each of which costs accuracy (1e-13 instead
    of 1e-15 at h = 0.04 s, measured against the exact modal transition matrix).
    """
    a = np.array(a, dtype=float)
    n = a.shape[0]
    d = np.ones(n)
    for _ in range(100):
        done = True
        for i in range(n):
            c = np.sum(np.abs(a[:, i])) - abs(a[i, i])
            r = np.sum(np.abs(a[i, :])) - abs(a[i, i])
            if c == 0.0 or r == 0.0:
                continue
            f, s = 1.0, c + r
            while c < r / 2.0:
                c, r, f = c * 2.0, r / 2.0, f * 2.0
            while c >= r * 2.0:
                c, r, f = c / 2.0, r * 2.0, f / 2.0
            if c + r < 0.95 * s:
                done = False
                d[i] *= f
                a[i, :] /= f
                a[:, i] *= f
        if done:
            break
    return a, d


def zoh(A: np.ndarray, B: np.ndarray, h: float):
    """Transition matrices of one zero-order-hold step.

    Parameters
    ----------
    A : ndarray, shape (n, n)
        System matrix [1/s].
    B : ndarray, shape (n, m)
        Input matrix.
    h : float
        Step [s], >= 0.

    Returns
    -------
    Phi : ndarray, shape (n, n)
    Gamma : ndarray, shape (n, m)
    """
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = A * h
    aug[:n, n:] = B * h
    bal, d = balance(aug)
    e = expm(bal) * np.outer(d, 1.0 / d)  # expm(D X D^-1) = D expm(X) D^-1
    return e[:n, :n].copy(), e[:n, n:].copy()


class Stepper:
    """State of ``x' = A x + B u`` (and outputs ``y = C x``) advanced exactly over steps of any size.

    The transition matrices are cached per step size, keyed by the step rounded to
    :data:`STEP_DIGITS` significant digits (so a host's round-off in h reuses the cache entry).
    One step is one matrix-vector product [x'; y] = [[Phi, Gamma], [C Phi, C Gamma]] [x; u]
    written straight into the other of two buffers laid out [u, x, y] (so [u, x] is read and
    [x', y] written contiguously: no copy, no allocation; the same h as last time skips the cache
    look-up). The input lives in both buffers; write it with :meth:`set_input` or pass it to
    :meth:`step`.

    Parameters
    ----------
    A, B : ndarray
        State-space matrices.
    x0 : ndarray, optional
        Initial state (zeros by default).
    C : ndarray, optional
        Readout; with it :attr:`y` holds the outputs after each step.
    max_cached : int
        Step sizes kept in the cache.
    """

    def __init__(self, A, B, x0=None, C=None, max_cached: int = 8):
        self.A = np.asarray(A, dtype=float)
        self.B = np.asarray(B, dtype=float)
        self.C = None if C is None else np.asarray(C, dtype=float)
        n, m = self.B.shape
        p = 0 if C is None else self.C.shape[0]
        self._n, self._m = n, m
        self._Z = (np.zeros(m + n + p), np.zeros(m + n + p))
        self._in = tuple(Z[:m + n] for Z in self._Z)
        self._out = tuple(Z[m:] for Z in self._Z)
        self._xs = tuple(Z[m:m + n] for Z in self._Z)
        self._ys = tuple(Z[m + n:] for Z in self._Z)
        self._us = tuple(Z[:m] for Z in self._Z)
        self._k = 0  # the buffer holding the current state
        self.x = np.zeros(n) if x0 is None else x0
        self._cache: dict[float, tuple] = {}
        self._max = max_cached
        self._eig = None  # A's eigenbasis, for step sizes beyond the cache
        self._last = (None, None)
        self.expm_count = 0

    @property
    def x(self) -> np.ndarray:
        """The state (a view: copy it to keep it)."""
        return self._xs[self._k]

    @x.setter
    def x(self, value):
        k = self._k
        self._xs[k][:] = value
        if self.C is not None:
            self._ys[k][:] = self.C @ self._xs[k]

    @property
    def y(self) -> np.ndarray:
        """Outputs C x (a view, valid until the next step)."""
        return self._ys[self._k]

    @property
    def u(self) -> np.ndarray:
        """The held input (read-only view: write with :meth:`set_input`)."""
        return self._us[self._k]

    def set_input(self, i: int, value: float) -> None:
        """Hold ``value`` on input ``i`` from the next step on."""
        self._us[0][i] = value
        self._us[1][i] = value

    def matrices(self, h: float):
        """(Phi, Gamma) for step ``h`` [s] from the cache, computing them once."""
        return self._entry(h)[0]

    def _entry(self, h: float):
        key = float(f"{h:.{STEP_DIGITS - 1}e}")
        hit = self._cache.get(key)
        if hit is None:
            if len(self._cache) >= self._max:  # a host varying its step: no expm per step
                return self._modal(h)
            phi, gamma = zoh(self.A, self.B, h)
            G = np.hstack([phi, gamma])[:, np.r_[self._n:self._n + self._m, 0:self._n]]  # columns [u, x]
            if self.C is not None:
                G = np.vstack([G, self.C @ G])
            hit = self._cache[key] = ((phi, gamma), G)
            self.expm_count += 1
        return hit

    def _modal(self, h: float):
        """(Phi, Gamma) and the step matrix for a step beyond the cache, from A's eigenbasis
        (A = V diag(lam) V^-1: Phi = V e^{lam h} V^-1, Gamma = V diag(h phi1(lam h)) V^-1 B), some
        twenty times cheaper than an exponential; the exponential where V is ill-conditioned."""
        if self._eig is None:
            lam, V = np.linalg.eig(self.A)
            ok = np.linalg.cond(V) < 1e6
            self._eig = (lam, V, np.linalg.inv(V) if ok else None)
        lam, V, Vi = self._eig
        if Vi is None:
            phi, gamma = zoh(self.A, self.B, h)
        else:
            phi = ((V * np.exp(lam * h)) @ Vi).real
            gamma = ((V * (h * _phi1(lam * h))) @ (Vi @ self.B)).real
        G = np.hstack([phi, gamma])[:, np.r_[self._n:self._n + self._m, 0:self._n]]
        if self.C is not None:
            G = np.vstack([G, self.C @ G])
        return (phi, gamma), G

    def step(self, u, h: float) -> np.ndarray:
        """Advance by ``h`` [s] with input ``u`` held constant (None: keep :attr:`u`); returns the new
        state (a view)."""
        last_h, G = self._last
        if h != last_h:
            G = self._entry(h)[1]
            self._last = (h, G)
        if u is not None:
            self._us[0][:] = u
            self._us[1][:] = u
        k = self._k
        np.dot(G, self._in[k], out=self._out[1 - k])
        self._k = 1 - k
        return self._xs[1 - k]


def simulate(A, B, C, x0, u, h: float) -> np.ndarray:
    """Outputs ``C x`` at times 0, h, ..., N h for inputs ``u`` (shape (N, m)) held over each step.

    Returns
    -------
    ndarray, shape (N + 1, p)
    """
    st = Stepper(A, B, x0, C)
    u = np.atleast_2d(np.asarray(u, dtype=float))
    ys = [st.y.copy()]
    for k in range(u.shape[0]):
        st.step(u[k], h)
        ys.append(st.y.copy())
    return np.array(ys)
