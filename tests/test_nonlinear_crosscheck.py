"""Independent cross-check: the nonlinear rigid body by Newton-Euler (peterfmu.nonlinear) shares no
code with the Lagrangian derivation. It must agree with the consistent linearization and not with eq. (1)."""
import numpy as np
import pytest
from scipy.linalg import eigh

from conftest import PAPER_ANGLES
from peterfmu.model import assemble
from peterfmu.nonlinear import RigidPendulum
from peterfmu.parameters import Values
from peterfmu.statespace import simulate

CASES = [{}, PAPER_ANGLES, {"theta0": 0.05, "eta0": 0.03, "phi0": 0.4, "I22": 3.0e-4, "l_c": 0.72}]


def lagrangian_frequencies(overrides):
    lin = assemble("single", overrides)
    return np.sqrt(eigh(lin.K, lin.M, eigvals_only=True)) / (2 * np.pi)


@pytest.mark.parametrize("overrides", CASES)
def test_newton_euler_linearization_matches_the_consistent_model(overrides):
    """Numerical Jacobian of the Newton-Euler equations vs the Lagrangian eigenproblem: 1e-9 relative
    (central differences with h = 1e-6 are good to ~1e-10 here)."""
    rp = RigidPendulum.from_values(Values("single", overrides).values)
    np.testing.assert_allclose(rp.linearized_frequencies(), lagrangian_frequencies(overrides), rtol=1e-9)


def test_newton_euler_does_not_reproduce_the_eq1_doublet():
    rp = RigidPendulum.from_values(Values("single", PAPER_ANGLES).values)
    f = rp.linearized_frequencies()
    split_ne = (f[2] - f[1]) * 1e3
    f_paper = lagrangian_frequencies(dict(PAPER_ANGLES, paper_eq1=True))
    assert split_ne == pytest.approx(0.0082, abs=0.0003)            # what the consistent model gives
    assert (f_paper[2] - f_paper[1]) * 1e3 / split_ne > 1000         # eq. (1): 14.7 mHz


def test_nonlinear_time_record_follows_the_consistent_linear_model():
    """20 s of the nonlinear rigid body (DOP853, rtol 1e-10) from a 1e-6 rad displacement against the
    consistent linear model's exact response: agreement to 1e-4 of each channel's amplitude plus the
    second-order terms a linear model leaves out, 2 |dq|^2 (1 + omega_s T), times l_c for positions
    (the lift of a swing in z; the secular precession about z of an elliptical swing); eq. (1)'s
    14.7 mHz doublet drifts by 2 pi 14.7 mHz 20 s = 1.8 rad of phase, an order-1 difference."""
    overrides = dict(PAPER_ANGLES)
    v = Values("single", overrides).values
    rp = RigidPendulum.from_values(v)
    dq0 = np.array([1e-6, -0.5e-6, 1e-6, 1e-9])
    fs, T = 10.0, 20.0
    t, obs_nl = rp.simulate(dq0, T, fs, rtol=1e-10, atol=1e-14)
    lin = assemble("single", overrides)
    A, B, C, _ = lin.state_space()
    x0 = np.concatenate([dq0, np.zeros(4)])
    obs_lin = simulate(A, B, C, x0, np.zeros((len(t) - 1, 6)), 1 / fs)
    second_order = 2 * np.max(np.abs(dq0[:3])) ** 2 * (1 + 2 * np.pi * 0.5705 * T)
    for k in range(6):
        scale = np.max(np.abs(obs_lin[:, k]))
        tol = 1e-4 * scale + second_order * (v["l_c"] if k < 3 else 1.0)
        assert np.max(np.abs(obs_nl[:, k] - obs_lin[:, k])) < tol, f"channel {k}"
    lin_p = assemble("single", dict(overrides, paper_eq1=True))
    Ap, Bp, Cp, _ = lin_p.state_space()
    obs_p = simulate(Ap, Bp, Cp, x0, np.zeros((len(t) - 1, 6)), 1 / fs)
    assert np.max(np.abs(obs_nl[:, 0] - obs_p[:, 0])) > 0.1 * np.max(np.abs(obs_nl[:, 0]))
