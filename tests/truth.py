"""A record of the 1-DoF pendulum written here from the physics, apart from peterfmu's model
(shared by the tests that check the inference on independent physics)."""
import math

import numpy as np
from scipy.linalg import expm

from peterfmu.measurement import Measurement
from peterfmu.model import OUTPUTS


def truth_record(duration=7200.0, fs=2.0, seed=7, eps=0.015, alpha=0.4, red=True, drift=True, gaps=True):
    """A record of the 1-DoF pendulum written here from the physics, not from peterfmu's assembly:
    the swing as two oscillators along the principal axes of an anisotropic stiffness (the stiff one
    along w = (sin alpha, -cos alpha) in (theta, eta), omega^2 (1 + eps)), the torsion and the bounce,
    driven by white forces at the cube centre and a torque about the fibre, started ringing; the
    readout x = -l_c eta, y = l_c theta, z = -delta with white noise, AR(1) readout noise (a 0.01 Hz
    corner) and a random-walk drift per channel, and two gaps."""
    rng = np.random.default_rng(seed)
    m, I11, I33, l0, l1, kt, kb, g = 0.106, 2.76e-4, 3.71e-5, 0.65, 0.11, 6.77e-9, 299.6, 9.81
    lcm = l0 + l1
    Isw = I11 + m * lcm ** 2
    ws2 = m * g * lcm / Isw
    T = 1.0 / fs
    n = int(duration * fs)
    w = np.array([math.sin(alpha), -math.cos(alpha)])
    u = np.array([math.cos(alpha), math.sin(alpha)])
    # oscillators: (inertia, stiffness, start amplitude)
    osc = [(Isw, ws2 * Isw * (1 + eps), 1e-5), (Isw, ws2 * Isw, 8e-6), (I33, kt, 1e-4), (m, kb, 0.0)]
    Fasd, tasd = 3e-10, 1e-13
    coords = np.zeros((n, 4))
    for j, (inert, k, a0) in enumerate(osc):
        A = np.array([[0.0, 1.0], [-k / inert, 0.0]])
        Ad = expm(A * T)
        # white generalized force (two-sided PSD q) over a sample: Q = int e^{As} b b' e^{A's} ds q
        lever = lcm if j < 2 else 1.0
        q = (Fasd * lever) ** 2 / 2 if j < 2 else ((tasd ** 2 / 2) if j == 2 else (3e-9) ** 2 / 2)
        M = np.zeros((4, 4))
        M[:2, :2] = -A * T
        M[:2, 2:] = np.outer([0, 1 / inert], [0, 1 / inert]) * q * T
        M[2:, 2:] = A.T * T
        E = expm(M)
        Qd = E[2:, 2:].T @ E[:2, 2:]
        L = np.linalg.cholesky(0.5 * (Qd + Qd.T) + 1e-40 * np.eye(2))
        x = np.array([a0, 0.0])
        for i in range(n):
            coords[i, j] = x[0]
            x = Ad @ x + L @ rng.standard_normal(2)
    qw, qu = coords[:, 0], coords[:, 1]
    theta = qw * w[0] + qu * u[0]
    eta = qw * w[1] + qu * u[1]
    ch = np.column_stack([-lcm * eta, lcm * theta, -coords[:, 3], theta, eta, coords[:, 2]])
    white = np.array([1e-9] * 3 + [1e-8] * 3) * math.sqrt(fs / 2)
    ch = ch + rng.standard_normal(ch.shape) * white
    if red:
        a = math.exp(-2 * math.pi * 0.01 * T)
        e = np.zeros(6)
        for i in range(n):
            e = a * e + rng.standard_normal(6) * white * 0.5
            ch[i] += e
    if drift:
        ch += np.cumsum(rng.standard_normal(ch.shape) * white * 0.002, axis=0) + rng.standard_normal(6) * white * 10
    if gaps:
        ch[n // 4:n // 4 + 100] = np.nan
        ch[n // 2:n // 2 + 30, 3] = np.nan
    ok = np.isfinite(ch).all(axis=1)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
    segs = [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]
    return Measurement("<truth>", fs, 0.0, {c: ch[:, i] for i, c in enumerate(OUTPUTS)}, segs)


def write_hdf5(m: Measurement, path) -> str:
    """``m`` in the HDF5 layout :func:`peterfmu.measurement.read_hdf5` reads (NaN: the gaps)."""
    import h5py
    with h5py.File(path, "w") as f:
        f.create_dataset("time", data=m.t0 + np.arange(m.n) / m.fs)
        for c, v in m.channels.items():
            f.create_dataset(c, data=v)
    return str(path)
