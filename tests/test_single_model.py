"""The 1-soft-DoF model: the two conventions, what eq. (1) leaves out, the doublet it predicts.

References: the seed paper (eq. 1 and the footnote values), and our own first-order expansion
of the consistent linearization (the K couplings below).
"""
import numpy as np
import pytest
from scipy.linalg import eigh

from conftest import PAPER_ANGLES
from peterfmu.model import assemble
from peterfmu.modes import closed_forms, normal_modes
from peterfmu.parameters import Values

V = Values("single").values
LCM = V["l0"] + V["l1"]
MGL1 = V["m"] * V["g"] * V["l1"]


def frequencies(**overrides):
    lin = assemble("single", overrides)
    return np.sqrt(eigh(lin.K, lin.M, eigvals_only=True)) / (2 * np.pi)


def test_without_misalignment_both_conventions_are_four_uncoupled_oscillators():
    cons, paper = assemble("single"), assemble("single", {"paper_eq1": True})
    for lin in (cons, paper):
        for mat in (lin.M, lin.K):
            off = mat - np.diag(np.diag(mat))
            assert np.max(np.abs(off)) <= 1e-15 * np.max(np.abs(mat))
    np.testing.assert_allclose(cons.M, paper.M, rtol=1e-14, atol=0)
    np.testing.assert_allclose(cons.K, paper.K, rtol=1e-14, atol=0)
    # seed paper, four uncoupled equations before eq. (1): I'11, I'22, I33, m and m g l_cm, kappa_t, kappa_b
    np.testing.assert_allclose(np.diag(cons.M), [V["I11"] + V["m"] * LCM ** 2, V["I22"] + V["m"] * LCM ** 2,
                                                 V["I33"], V["m"]], rtol=1e-14)
    np.testing.assert_allclose(np.diag(cons.K), [V["m"] * V["g"] * LCM] * 2 + [V["kappa_t"], V["kappa_b"]],
                               rtol=1e-14)


def test_ideal_eigenfrequencies_equal_the_closed_forms():
    cf = closed_forms(V)  # omega_t = sqrt(kappa_t/I33), omega_s = sqrt(m g l_cm/I'11), omega_b = sqrt(kappa_b/m)
    expected = sorted([cf["torsion"], cf["swing x"], cf["swing y"], cf["bounce"]])
    np.testing.assert_allclose(frequencies(), expected, rtol=1e-12)
    # the seed paper's expected lines: torsion 2.2 mHz and swing 0.56 Hz (two significant digits)
    assert cf["torsion"] == pytest.approx(2.2e-3, rel=0.03)
    assert cf["swing x"] == pytest.approx(0.56, rel=0.02)


def test_bounce_from_the_papers_kappa_b_and_m_is_8p46_hz_not_its_8p8_hz():
    f = closed_forms(V)["bounce"]
    assert f == pytest.approx(8.4613, abs=5e-4)     # sqrt(299.6 / 0.106) / 2 pi
    assert abs(f - 8.8) > 0.3                         # the paper's quoted 8.8 Hz does not follow


@pytest.mark.parametrize("angles", [(0.036, -0.0084), (-0.02, 0.03)])
def test_consistent_mass_matrix_equals_eq1_to_first_order(angles):
    """M_consistent - M_eq1 must shrink as the square of the misalignment (ratio 4 per halving, +-10 %)."""
    diffs = []
    for eps in (1.0, 0.5, 0.25):
        a = {"theta0": eps * angles[0], "eta0": eps * angles[1]}
        diffs.append(np.max(np.abs(assemble("single", a).M - assemble("single", dict(a, paper_eq1=True)).M)))
    assert diffs[0] / diffs[1] == pytest.approx(4.0, rel=0.1)
    assert diffs[1] / diffs[2] == pytest.approx(4.0, rel=0.1)


def test_consistent_stiffness_has_the_first_order_gravity_couplings_eq1_leaves_out():
    """Derived by hand (rotation order Rx Ry Rz): K_th,ph = -m g l1 eta0, K_et,ph = m g l1 theta0,
    K_th,de = -m g l1 theta0 / l_cm, K_et,de = -m g l1 eta0 / l_cm. Checked to 1e-3 at 1 mrad."""
    th0, et0 = 1e-3, -0.7e-3
    K = assemble("single", {"theta0": th0, "eta0": et0}).K
    expected = {(0, 2): -MGL1 * et0, (1, 2): MGL1 * th0, (0, 3): -MGL1 * th0 / LCM, (1, 3): -MGL1 * et0 / LCM}
    for (i, j), value in expected.items():
        assert K[i, j] == pytest.approx(value, rel=1e-3)
        assert K[j, i] == K[i, j]
    Kp = assemble("single", {"theta0": th0, "eta0": et0, "paper_eq1": True}).K
    assert np.count_nonzero(Kp - np.diag(np.diag(Kp))) == 0  # eq. (1): K stays diagonal


def test_eq1_splits_the_swing_by_14p7_mhz_at_the_papers_angles():
    """The seed paper's eq. (1) with theta0 = 36 mrad, eta0 = -8.4 mrad gives about 14.7 mHz (the paper reads 14 mHz)."""
    f = frequencies(paper_eq1=True, **PAPER_ANGLES)
    assert (f[2] - f[1]) * 1e3 == pytest.approx(14.70, abs=0.01)


def test_consistent_model_barely_splits_the_swing_at_the_papers_angles():
    """The consistent linearization (the nonlinear rigid-body simulation agrees) gives about 0.008 mHz, 1800 times less than eq. (1)."""
    f = frequencies(**PAPER_ANGLES)
    assert (f[2] - f[1]) * 1e3 == pytest.approx(0.0082, abs=0.0003)


def test_eq1_doublet_is_tilted_by_minus_13_degrees_in_the_xy_plane():
    """Seed paper Fig. 1: the Lissajous envelope is tilted by about -13 degrees; arctan(eta0/theta0) = -13.1."""
    modes = normal_modes(assemble("single", dict(PAPER_ANGLES, paper_eq1=True)))
    upper = modes[2]
    assert upper.tilt_deg == pytest.approx(np.degrees(np.arctan(-0.0084 / 0.036)), abs=0.05)


def test_phi0_matters_only_when_I11_differs_from_I22():
    base = dict(theta0=0.03, eta0=0.02)
    for paper in (False, True):
        # rtol 1e-10: the torsion eigenvalue is 1e-7 of the bounce's, eigh resolves it to ~1e-16 / 1e-7 * 10
        np.testing.assert_allclose(frequencies(paper_eq1=paper, phi0=0.5, **base),
                                   frequencies(paper_eq1=paper, **base), rtol=1e-10)
    f_a = frequencies(I22=3.0e-4, phi0=0.0, **base)
    f_b = frequencies(I22=3.0e-4, phi0=0.5, **base)
    assert np.max(np.abs(f_a / f_b - 1)) > 1e-6
    M = assemble("single", dict(I22=3.0e-4, phi0=0.5)).M
    # principal axes turned by phi0 about the fibre: M_theta,eta = (I11 - I22) sin(phi0) cos(phi0)
    assert M[0, 1] == pytest.approx((V["I11"] - 3.0e-4) * np.sin(0.5) * np.cos(0.5), rel=1e-12)


def test_consistent_equilibrium_puts_the_centre_of_mass_below_the_suspension_point():
    from peterfmu import _kinematics as kin
    from peterfmu.model import geometry_vector
    lin = assemble("single", PAPER_ANGLES)
    cm = kin.single_tm_position(lin.q_eq, geometry_vector("single", Values("single", PAPER_ANGLES).values))
    assert np.max(np.abs(cm[:2])) < 1e-15
    assert lin.q_eq[0] == pytest.approx(-V["l1"] * 0.036 / LCM, rel=0.01)  # fibre tilt ~ -l1 theta0 / l_cm


def test_rigid_swing_readout_follows_the_conventions():
    """DEVELOPERS.md: x = -l_c eta, y = +l_c theta, z = -delta."""
    lin = assemble("single")
    assert lin.Cq[0, 1] == pytest.approx(-LCM, rel=1e-14)
    assert lin.Cq[1, 0] == pytest.approx(LCM, rel=1e-14)
    assert lin.Cq[2, 3] == pytest.approx(-1.0, rel=1e-14)
    np.testing.assert_allclose(lin.Cq[3:, :3], np.eye(3), atol=1e-15)
    lin = assemble("single", {"l_c": 0.70})
    assert lin.Cq[0, 1] == pytest.approx(-0.70, rel=1e-14)
