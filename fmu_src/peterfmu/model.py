"""Assembly of the linearized pendulum: M q'' + C q' + K q = B u, y = Cq q.

This is the one place where the state-space model is put together. The
kinematics come from the symbolic derivation (:mod:`peterfmu.derive`, written to
``_kinematics.py``); effects (:mod:`peterfmu.effects`) add their terms last.

Two conventions (parameter ``paper_eq1``):

* consistent (default): the Lagrangian linearized about the true equilibrium.
  With a misalignment the centre of mass is off the fibre line, so the fibre
  hangs tilted until the centre of mass is below the suspension point;
  M and K are the mass matrix and the Hessian of the potential there.
* paper: the seed paper's eq. (1) exactly as printed (single model), i.e. M
  expanded about the untilted configuration and K left diagonal. For the double
  model, whose equations the paper does not print, the same rule: M at the
  untilted configuration with the misalignments, K of the aligned pendulum.
  In both the readout and the inputs are those of the aligned pendulum
  (x = -l_c eta, y = l_c theta, z = -delta), the observables the paper uses.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from . import _kinematics as kin
from .parameters import ParameterError, Values

INPUTS = ("F_x", "F_y", "F_z", "tau_x", "tau_y", "tau_z")
INPUT_UNITS = ("N", "N", "N", "N.m", "N.m", "N.m")
OUTPUTS = ("x", "y", "z", "theta", "eta", "phi")
OUTPUT_UNITS = ("m", "m", "m", "rad", "rad", "rad")

# coordinate layout of each model: the generated kinematics' names, and per body
# (mass, inertias, twist spring, axial spring) parameter names
_BODIES = {
    "single": {"tm": dict(mass="m", inertia=("I11", "I22", "I33"), twist=("phi", None, "kappa_t"),
                          axial=("delta", "kappa_b"))},
    "double": {"crossbar": dict(mass="a_m", inertia=("a_I11", "a_I22", "a_I33"),
                                twist=("phi_a", None, "a_kappa_t"), axial=("delta_a", "a_kappa_b")),
               "tm": dict(mass="m", inertia=("I11", "I22", "I33"), twist=("phi_b", "phi_a", "kappa_t"),
                          axial=("delta_b", "kappa_b"))},
}


def coordinates(model: str) -> tuple:
    """Generalized coordinates of ``model`` ("single": 4, "double": 8)."""
    return getattr(kin, f"{model.upper()}_COORDINATES")


def geometry_vector(model: str, v: dict, aligned: bool = False) -> np.ndarray:
    """The geometry parameters in the order the generated kinematics expect.

    ``a_cm_y`` is not a free parameter: the counterweights balance the TM so that
    the whole pendulum's centre of mass is on the upper fibre's axis.
    """
    vals = dict(v)
    if model == "double":
        vals["a_cm_y"] = -v["m"] * v["a_arm"] / v["a_m"]
    names = getattr(kin, f"{model.upper()}_GEOMETRY")
    out = np.array([vals[n] for n in names], dtype=float)
    if aligned:
        for i, n in enumerate(names):
            if n.endswith(("theta0", "eta0", "phi0")):
                out[i] = 0.0
    return out


def _fn(model, body, what):
    return getattr(kin, f"{model}_{body}_{what}")


@dataclass
class LinearModel:
    """Linearized equations ``M q'' + C q' + K q = B u`` and readout ``y = Cq q + Cv q'``.

    Attributes
    ----------
    model : str
        "single" or "double".
    coordinates : tuple of str
        Generalized coordinates q (angles [rad], elongations [m]) as deviations
        from the equilibrium ``q_eq``.
    M, C, K : ndarray, shape (n, n)
        Mass [kg m^2 / kg], damping and stiffness matrices.
    B : ndarray, shape (n, 6)
        Generalized forces per unit input, inputs :data:`INPUTS` [N, N m].
    Cq, Cv : ndarray, shape (6, n)
        Observables :data:`OUTPUTS` [m, rad] from coordinates and velocities.
    q_eq : ndarray, shape (n,)
        Equilibrium of the full (nonlinear) model in the generalized coordinates.
    """

    model: str
    coordinates: tuple
    M: np.ndarray
    C: np.ndarray
    K: np.ndarray
    B: np.ndarray
    Cq: np.ndarray
    Cv: np.ndarray
    q_eq: np.ndarray
    notes: list = field(default_factory=list)

    def index(self, name: str) -> int:
        """Position of coordinate ``name`` in q."""
        return self.coordinates.index(name)

    def state_space(self):
        """First-order form ``x' = A x + Bs u``, ``y = Cs x`` with ``x = [q, q']``.

        Returns
        -------
        A, Bs, Cs, D : ndarray
            Shapes (2n, 2n), (2n, 6), (6, 2n), (6, 6).
        """
        n = len(self.coordinates)
        # one LU of M for K, C and B together (column by column the same solve)
        minv_k, minv_c, minv_b = np.split(np.linalg.solve(self.M, np.hstack([self.K, self.C, self.B])), [n, 2 * n],
                                          axis=1)
        A = np.zeros((2 * n, 2 * n))  # [[0, I], [-M^-1 K, -M^-1 C]] (np.block took 0.2 ms of a search point's 1.7)
        A[:n, n:] = np.eye(n)
        A[n:, :n] = -minv_k
        A[n:, n:] = -minv_c
        Bs = np.zeros((2 * n, self.B.shape[1]))
        Bs[n:] = minv_b
        Cs = np.hstack([self.Cq, self.Cv])
        return A, Bs, Cs, np.zeros((Cs.shape[0], Bs.shape[1]))


def _mass_matrix(model, q, p, v):
    n = len(q)
    M = np.zeros((n, n))
    for body, spec in _BODIES[model].items():
        J = _fn(model, body, "jacobian")(q, p)
        W = _fn(model, body, "angular_jacobian")(q, p)
        F = _fn(model, body, "frame")(q, p)
        inertia = F @ np.diag([v[k] for k in spec["inertia"]]) @ F.T
        M += v[spec["mass"]] * J.T @ J + W.T @ inertia @ W
    return M


def _springs(model, names, v):
    """Hessian of the fibre potentials: twist 1/2 kappa (phi - phi_parent)^2 and
    axial 1/2 kappa_b (delta + s)^2 (s: static stretch, so delta = 0 at rest)."""
    n = len(names)
    K = np.zeros((n, n))
    for spec in _BODIES[model].values():
        child, parent, kappa = spec["twist"]
        d = np.zeros(n)
        d[names.index(child)] = 1.0
        if parent:
            d[names.index(parent)] = -1.0
        K += v[kappa] * np.outer(d, d)
        j = names.index(spec["axial"][0])
        K[j, j] += v[spec["axial"][1]]
    return K


def _gravity_gradient(model, q, p, v):
    g = np.zeros(len(q))
    for body, spec in _BODIES[model].items():
        g += v[spec["mass"]] * v["g"] * _fn(model, body, "jacobian")(q, p)[2]
    return g


def _gravity_hessian(model, q, p, v):
    H = np.zeros((len(q), len(q)))
    for body, spec in _BODIES[model].items():
        H += v[spec["mass"]] * v["g"] * _fn(model, body, "height_hessian")(q, p)
    return H


def equilibrium(model: str, v: dict, tol: float = 1e-12, max_iter: int = 50) -> np.ndarray:
    """True static equilibrium of the nonlinear pendulum (all elongations 0 by the
    definition of l0), found by Newton's method on the potential's gradient.

    Returns
    -------
    ndarray, shape (n,)
        Equilibrium coordinates [rad, m].
    """
    names = coordinates(model)
    p = geometry_vector(model, v)
    free = [i for i, n in enumerate(names) if not n.startswith("delta")]
    springs = _springs(model, names, v)
    # everything the iteration reads: a search over an effect's parameters asks for the same
    # equilibrium thousands of times
    key = (model, tol, max_iter, p.tobytes(), springs.tobytes(), float(v["g"]),
           tuple(float(v[spec["mass"]]) for spec in _BODIES[model].values()))
    if key in _EQUILIBRIA:
        return _EQUILIBRIA[key].copy()
    q = _newton(model, v, p, free, springs, tol, max_iter)
    if len(_EQUILIBRIA) > 4096:
        _EQUILIBRIA.clear()
    _EQUILIBRIA[key] = q.copy()
    return q


_EQUILIBRIA = {}


def _newton(model, v, p, free, springs, tol, max_iter):
    """Newton's method of :func:`equilibrium` from the untilted pendulum."""
    q = np.zeros(len(springs))
    for _ in range(max_iter):
        grad = (_gravity_gradient(model, q, p, v) + springs @ q)[free]
        hess = (_gravity_hessian(model, q, p, v) + springs)[np.ix_(free, free)]
        step = np.linalg.solve(hess, grad)
        q[free] -= step
        if np.max(np.abs(step)) < tol:  # quadratic convergence: the next step is at round-off
            q[free] -= np.linalg.solve(hess, (_gravity_gradient(model, q, p, v) + springs @ q)[free])
            break
    else:  # pragma: no cover - the potential is convex near the origin for allowed parameters
        raise ParameterError("no static equilibrium found near the untilted pendulum")
    return q


def _paper_eq1(v: dict) -> np.ndarray:
    """Mass matrix of the seed paper's eq. (1), with its exact q_theta and q_eta.

    The paper writes I'11 in both swing rows (it assumes I'11 = I'22); we use
    I'22 in the eta row, which is the same for its parameters.
    """
    m, l1 = v["m"], v["l1"]
    lcm = v["l0"] + l1
    th0, et0 = v["theta0"], v["eta0"]
    q_th = v["I11"] - v["I33"] + (l1 / lcm) * (v["I33"] + m * lcm ** 2)
    q_et = v["I11"] - v["I33"] + m * lcm * l1
    # rows: theta, eta, phi, delta (eq. 1, terms multiplying second derivatives)
    return np.array([
        [v["I11"] + m * lcm ** 2, 0.0, -et0 * q_th, -m * l1 * th0],
        [0.0, v["I22"] + m * lcm ** 2, th0 * q_et, -m * l1 * et0],
        [-et0 * q_th, th0 * q_et, v["I33"], 0.0],
        [-m * l1 * th0, -m * l1 * et0, 0.0, m],
    ])


def _readout_and_inputs(model, q, p, names):
    """Observables and input matrix from the kinematics at configuration q."""
    n = len(names)
    Jc = _fn(model, "cube", "jacobian")(q, p)
    W = _fn(model, "tm", "angular_jacobian")(q, p)
    Jm = _fn(model, "tm", "jacobian")(q, p)
    Cq = np.vstack([Jc, W])
    B = np.hstack([Jm.T, W.T])  # generalized force of a force at the CM and a torque on the TM
    assert Cq.shape == (6, n)
    return Cq, B


def assemble(model: str = "single", values: Values | dict | None = None, effects=()) -> LinearModel:
    """Assemble the linearized model of ``model`` with the given parameter values and effects.

    Parameters
    ----------
    model : {"single", "double"}
        1 soft DoF (crossbar fastened) or 2 soft DoF (crossbar released).
    values : Values or dict, optional
        Parameter values (a dict is read as overrides of the table's defaults).
    effects : sequence of Effect
        Effects added to the ideal pendulum, in order.

    Returns
    -------
    LinearModel
    """
    if not isinstance(values, Values):
        values = Values(model, dict(values or {}), extra=tuple(r for e in effects for r in e.params))
    v = values.values
    for effect in effects:  # effects acting through the nominal parameters (e.g. I11 != I22)
        v = effect.adjust(v)
    names = coordinates(model)
    n = len(names)
    if v["paper_eq1"]:
        q0 = np.zeros(n)
        p_al = geometry_vector(model, v, aligned=True)
        M = _paper_eq1(v) if model == "single" else _mass_matrix(model, q0, geometry_vector(model, v), v)
        K = _gravity_hessian(model, q0, p_al, v) + _springs(model, names, v)
        Cq, B = _readout_and_inputs(model, q0, p_al, names)
        q_eq = q0
    else:
        q_eq = equilibrium(model, v)
        p = geometry_vector(model, v)
        M = _mass_matrix(model, q_eq, p, v)
        K = _gravity_hessian(model, q_eq, p, v) + _springs(model, names, v)
        Cq, B = _readout_and_inputs(model, q_eq, p, names)
    lin = LinearModel(model, names, M, np.zeros((n, n)), K, B, Cq, np.zeros((6, n)), q_eq)
    from .effects import apply
    for effect in effects:
        lin = apply(effect, lin, v)
    _check_regular(lin, v)
    return lin


SINGULAR_COND = 1e12
"""Condition number of the mass matrix beyond which the model is refused as singular."""


def _check_regular(lin: LinearModel, v: dict):
    """Refuse values (each inside its own range) that together make M q'' + K q = B u singular or
    not finite, naming the masses and inertias: the model's equations would be NaN, not wrong."""
    finite = all(np.all(np.isfinite(a)) for a in (lin.M, lin.K, lin.C, lin.B, lin.Cq))
    s = np.linalg.svd(lin.M, compute_uv=False) if finite else np.array([np.inf, 0.0])
    if finite and s[-1] > s[0] / SINGULAR_COND:
        return
    names = [n for spec in _BODIES[lin.model].values() for n in (spec["mass"], *spec["inertia"])]
    cond = s[0] / s[-1] if s[-1] > 0 else np.inf
    raise ParameterError("the model is singular at these values (" + ", ".join(f"{n} = {v[n]:g}" for n in names)
                         + f"; mass matrix condition number {cond:.3g}): allowed masses and inertias that keep it "
                         f"below {SINGULAR_COND:g}")


def initial_state(lin: LinearModel, v: dict) -> np.ndarray:
    """State [q, q'] from the start parameters (``theta_start``, ``theta_dot_start``, ...; the
    crossbar's carry the prefix ``a_``), displacements and rates from equilibrium."""
    n = len(lin.coordinates)
    x0 = np.zeros(2 * n)
    for k, coord in enumerate(lin.coordinates):
        base, _, body = coord.partition("_")
        prefix = "a_" if body == "a" else ""
        x0[k] = v[f"{prefix}{base}_start"]
        x0[n + k] = v[f"{prefix}{base}_dot_start"]
    return x0


def with_terms(lin: LinearModel, **changes) -> LinearModel:
    """Copy of ``lin`` with some matrices replaced (helper for effects)."""
    return replace(lin, **changes)
