"""Exact zero-order-hold stepping (peterfmu.statespace): no solver tolerance anywhere."""
import numpy as np
import pytest

from conftest import PAPER_ANGLES
from peterfmu.model import assemble
from peterfmu.statespace import Stepper, simulate


def _system(**overrides):
    A, B, C, _ = assemble("single", overrides).state_space()
    x0 = np.zeros(A.shape[0])
    x0[:4] = [1e-5, 2e-5, 1e-4, 1e-7]
    return A, B, C, x0


def test_outputs_do_not_depend_on_the_communication_step():
    """0.04 s and 1 s steps agree to 1e-9 of each channel's amplitude at common times."""
    A, B, C, x0 = _system(**PAPER_ANGLES)
    u_small = np.tile([1e-9, 0, 0, 0, 0, 2e-12], (25000, 1))      # constant inputs, held over every step
    fine = simulate(A, B, C, x0, u_small, 0.04)[::25]
    coarse = simulate(A, B, C, x0, u_small[:1000], 1.0)
    scale = np.max(np.abs(fine), axis=0)
    assert np.max(np.abs(fine - coarse) / scale) < 1e-9


def test_host_round_off_in_the_step_reuses_the_cached_transition_matrix():
    """fmpy passes h = t_next - t; its round-off must not trigger a new expm."""
    A, B, C, x0 = _system()
    for t0 in (0.0, 259200.0):                          # the start and the end of a 3-day run
        st = Stepper(A, B, x0)
        t = t0 + np.arange(20001) * 0.04
        for h in np.diff(t):
            st.step(np.zeros(6), float(h))
        assert st.expm_count <= 2                        # at most the two keys either side of 0.04


def test_constant_torque_gives_the_static_torsion_deflection():
    """tau_z / kappa_t in the ideal pendulum (seed paper: I33 phi'' + kappa_t phi = tau)."""
    A, B, C, _ = assemble("single").state_space()
    lin = assemble("single")
    tau = 1e-12
    x_static = -np.linalg.solve(A, B @ np.array([0, 0, 0, 0, 0, tau]))
    assert (C @ x_static)[5] == pytest.approx(tau / lin.K[2, 2], rel=1e-12)
