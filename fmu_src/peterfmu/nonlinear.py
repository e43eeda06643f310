"""Independent cross-check: the nonlinear rigid-body pendulum by Newton-Euler.

Nothing here comes from the Lagrangian or the symbolic derivation. The TM and
its fibre (a massless rod from the suspension point P1, rigid against bending
relative to the TM, free to pivot at P1, elastic in length and twist) are one
rigid body with a fixed point and a sliding joint along the fibre:

* Euler's law about the fixed point P1 (the pivot and the fibre tension act
  through P1, so they exert no torque about it):
  ``d/dt (Ic w + m r x v) = r x m g + tau_twist``, with
  ``d/dt(Ic w) = Ic w' + w x Ic w``;
* Newton's law along the fibre direction n (the fibre's tension is the only
  force there besides gravity): ``m a . n = m g . n + kappa_b (delta + s)``.

The kinematics are written by hand: r = -(l0 + delta) n + B c, n = R e3,
B = R R0, c = -l1 e3, v = -delta' n + w x r. The twist is the Tu angle phi of
R = Rx(theta) Ry(eta) Rz(phi), as in the paper; its torque is the one whose power
is -kappa_t phi phi'. The state is (theta, eta, phi, delta, w, delta').
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import fsolve


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _cross(a, b):
    """a x b for 3-vectors (numpy's cross is slow for single vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _rate_matrix(th, et):
    """Columns: the axes of theta', eta', phi' in w = th' ex + et' Rx ey + ph' Rx Ry ez."""
    rx = _rx(th)
    return np.column_stack([[1.0, 0, 0], rx[:, 1], (rx @ _ry(et))[:, 2]])


@dataclass
class RigidPendulum:
    """The 1-soft-DoF pendulum as a nonlinear rigid body (SI units, parameter names of the table)."""

    m: float
    I11: float
    I22: float
    I33: float
    l0: float
    l1: float
    kappa_t: float
    kappa_b: float
    g: float
    theta0: float = 0.0
    eta0: float = 0.0
    phi0: float = 0.0
    l_c: float | None = None

    @classmethod
    def from_values(cls, v: dict) -> "RigidPendulum":
        names = cls.__dataclass_fields__
        return cls(**{k: v[k] for k in names if k in v})

    def __post_init__(self):
        self.R0 = _rx(self.theta0) @ _ry(self.eta0) @ _rz(self.phi0)
        self.Ib = np.diag([self.I11, self.I22, self.I33])
        self.c = self.R0 @ np.array([0, 0, -self.l1])
        lc = self.l0 + self.l1 if self.l_c is None else self.l_c
        self.c_cube = self.R0 @ np.array([0, 0, -(lc - self.l0)])
        self.gvec = np.array([0, 0, -self.g])
        self.q_eq = self._equilibrium()
        n = self._rot(self.q_eq)[:, 2]
        self.s = self.m * self.g * n[2] / self.kappa_b  # static stretch

    def _rot(self, q):
        return _rx(q[0]) @ _ry(q[1]) @ _rz(q[2])

    def _cm(self, q):
        R = self._rot(q)
        return -(self.l0 + q[3]) * R[:, 2] + R @ self.c

    def _equilibrium(self):
        def horiz(a):
            return self._cm([a[0], a[1], 0.0, 0.0])[:2]
        sol = fsolve(horiz, [0.0, 0.0], xtol=1e-14)
        return np.array([sol[0], sol[1], 0.0, 0.0])

    def rhs(self, t, y, force=None, torque=None):
        """Time derivative of the state y = (theta, eta, phi, delta, w_x, w_y, w_z, delta')."""
        q, w, dd = y[:4], y[4:7], y[7]
        R = self._rot(q)
        n = R[:, 2]
        B = R @ self.R0
        Ic = B @ self.Ib @ B.T
        r = -(self.l0 + q[3]) * n + R @ self.c
        v = -dd * n + _cross(w, r)
        P = _rate_matrix(q[0], q[1])
        F = np.zeros(3) if force is None else force
        tau = np.zeros(3) if torque is None else torque
        tau_twist = np.linalg.solve(P.T, np.array([0.0, 0.0, -self.kappa_t * q[2]]))
        # velocity-dependent part of the CM acceleration: a = -dd'' n + w' x r + a_rest
        a_rest = -dd * _cross(w, n) + _cross(w, v)
        rxn = _cross(r, n)
        lhs = np.zeros((4, 4))
        lhs[:3, :3] = Ic + self.m * (r @ r * np.eye(3) - np.outer(r, r))
        lhs[:3, 3] = -self.m * rxn
        lhs[3, :3] = self.m * rxn
        lhs[3, 3] = -self.m
        rhs = np.empty(4)
        rhs[:3] = (_cross(r, self.m * self.gvec + F) + tau_twist + tau
                   - _cross(w, Ic @ w) - self.m * _cross(r, a_rest))
        rhs[3] = (self.m * self.gvec @ n + self.kappa_b * (q[3] + self.s) + F @ n
                  - self.m * a_rest @ n)
        sol = np.linalg.solve(lhs, rhs)
        qdot = np.concatenate([np.linalg.solve(P, w), [dd]])
        return np.concatenate([qdot, sol[:3], [sol[3]]])

    def observables(self, y):
        """TM observables (x, y, z of the cube centre from equilibrium [m]; small
        rotations about x, y, z from the equilibrium orientation [rad])."""
        q = y[:4]
        R = self._rot(q)
        pos = -(self.l0 + q[3]) * R[:, 2] + R @ self.c_cube
        Re = self._rot(self.q_eq)
        pos_e = -self.l0 * Re[:, 2] + Re @ self.c_cube
        dR = R @ Re.T
        rotvec = 0.5 * np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
        return np.concatenate([pos - pos_e, rotvec])

    def linearized_frequencies(self, h: float = 1e-6) -> np.ndarray:
        """Eigenfrequencies [Hz] of the numerically linearized Newton-Euler equations
        (central differences of :meth:`rhs` about the equilibrium), ascending."""
        y0 = np.concatenate([self.q_eq, np.zeros(4)])
        J = np.empty((8, 8))
        for k in range(8):
            d = np.zeros(8)
            d[k] = h
            J[:, k] = (self.rhs(0, y0 + d) - self.rhs(0, y0 - d)) / (2 * h)
        lam = np.linalg.eigvals(J)
        return np.sort(np.abs(lam.imag[lam.imag > 0])) / (2 * np.pi)

    def simulate(self, dq0, duration: float, fs: float, rtol: float = 1e-12, atol: float = 1e-15):
        """Free motion from a displacement dq0 (theta, eta, phi, delta) from equilibrium.

        Returns
        -------
        t : ndarray, shape (N,)
            Sample times [s] at rate fs [Hz].
        obs : ndarray, shape (N, 6)
            Observables x, y, z, theta, eta, phi.
        """
        y0 = np.concatenate([self.q_eq + np.asarray(dq0, float), np.zeros(4)])
        t = np.arange(int(round(duration * fs)) + 1) / fs
        sol = solve_ivp(self.rhs, (0, t[-1]), y0, method="DOP853", t_eval=t, rtol=rtol, atol=atol)
        if not sol.success:  # pragma: no cover
            raise RuntimeError(sol.message)
        return t, np.array([self.observables(y) for y in sol.y.T])
