"""The 2-soft-DoF model (crossbar released): same machinery as the 1-DoF model, crossbar parameters
fitted to the seed paper's reported 2-DoF peaks, the paper's channel statements, and what puts the
0.61 Hz line into y and z (the discrepancy the paper left open)."""
import numpy as np
import pytest
from scipy.linalg import eigh

from conftest import PAPER_ANGLES
from peterfmu.crossbar_fit import TARGETS_HZ, fit_crossbar
from peterfmu.effects import resolve
from peterfmu.model import _gravity_hessian, _mass_matrix, _springs, assemble, geometry_vector
from peterfmu.modes import normal_modes
from peterfmu.parameters import PARAMETERS, Values


def modes(**overrides):
    return normal_modes(assemble("double", overrides))


def by_name(ms, name):
    return next(m for m in ms if m.name == name)


def mode_readout(lin, f_target):
    w2, V = eigh(lin.K, lin.M)
    k = np.argmin(np.abs(np.sqrt(w2) / (2 * np.pi) - f_target))
    return np.abs(lin.Cq @ V[:, k])


def test_fastened_crossbar_block_is_the_single_pendulum():
    """With q_a = 0 the TM block of the double model's M and K is the 1-DoF model's (1e-12)."""
    for overrides in ({}, PAPER_ANGLES, {"theta0": 0.02, "eta0": 0.05, "phi0": 0.3, "I22": 3e-4}):
        single = assemble("single", overrides)
        vd = Values("double", overrides).values
        q = np.concatenate([np.zeros(4), single.q_eq])
        p = geometry_vector("double", vd)
        names = assemble("double", overrides).coordinates
        M = _mass_matrix("double", q, p, vd)[4:, 4:]
        K = (_gravity_hessian("double", q, p, vd) + _springs("double", names, vd))[4:, 4:]
        np.testing.assert_allclose(M, single.M, rtol=0, atol=1e-12 * np.abs(single.M).max())
        np.testing.assert_allclose(K, single.K, rtol=0, atol=1e-12 * np.abs(single.K).max())


def test_tm_lines_approach_the_single_pendulum_as_the_crossbar_gets_heavy_and_stiff():
    """A heavier, stiffer support moves less: the TM swing error falls ~ 1/a_m."""
    f_single = np.sqrt(eigh(*(lambda l: (l.K, l.M))(assemble("single")), eigvals_only=True)) / (2 * np.pi)
    errs = []
    for scale in (1.0, 10.0):
        ov = dict(a_m=3.969 * scale, a_I11=0.05 * scale, a_I22=0.05 * scale, a_I33=0.09 * scale,
                  a_kappa_t=7.8e-6 * scale, a_kappa_b=7500 * scale)
        f = np.array([m.frequency_hz for m in modes(**ov)])
        errs.append(abs(f[5] / f_single[2] - 1))   # the TM's x swing
    assert errs[1] < errs[0] / 8


def test_default_crossbar_reproduces_the_papers_2dof_peaks():
    """Seed paper, Sec. 2 / Fig. 4: ~1.4 mHz, 0.40 Hz, 0.58 Hz, 0.61 Hz; the defaults (4 significant
    digits of the fit) reproduce them to 1e-3, well inside the issue's 3 % / 10 %."""
    ms = modes()
    f = {m.name: m.frequency_hz for m in ms}
    assert f["torsion (crossbar)"] == pytest.approx(1.4e-3, rel=1e-3)
    assert f["swing x (crossbar)"] == pytest.approx(0.40, rel=1e-3)
    assert f["swing y (crossbar)"] == pytest.approx(0.40, rel=1e-3)
    assert f["swing y (TM)"] == pytest.approx(0.58, rel=1e-3)
    assert f["swing x (TM)"] == pytest.approx(0.61, rel=1e-3)
    assert sum(m.name.startswith("bounce") for m in ms) == 2


def test_crossbar_fit_is_reproducible_and_gives_the_table_defaults():
    """The fit solves its four lines to 1e-8 from two different starts, and the table defaults are its
    values to the 4 significant digits they are written with (5e-4 relative)."""
    for start in (None, {"a_l0": 1.6, "a_m": 2.0, "a_I33": 0.05, "a_kappa_t": 3e-6}):
        fit = fit_crossbar(start)
        assert max(abs(e) for e in fit.relative_error.values()) < 1e-8
        for name, value in fit.parameters.items():
            assert PARAMETERS[name].default == pytest.approx(value, rel=5e-4), name
    assert set(fit.frequencies_hz) == set(TARGETS_HZ)


def test_channel_statements_of_the_paper():
    """Seed paper, Fig. 4 text: torsion modes in phi and x; the 0.40 Hz peak in x, y and z; the 0.58 Hz
    swing not in x; two bouncing lines in z. Thresholds: 'appears' > 1e-3 of the mode's largest
    observable, 'absent' < 1e-6 (the TM torsion shows in x at 2e-4: its reaction turns the crossbar)."""
    ms = modes()
    ch = {m.name: m.channels for m in ms}
    assert ch["torsion (crossbar)"]["phi"] == 1.0 and ch["torsion (crossbar)"]["x"] > 0.1
    assert ch["torsion (TM)"]["phi"] == 1.0 and ch["torsion (TM)"]["x"] > 1e-4
    assert ch["swing x (crossbar)"]["x"] > 1e-3
    assert ch["swing y (crossbar)"]["y"] > 1e-3 and ch["swing y (crossbar)"]["z"] > 1e-3
    assert ch["swing y (TM)"]["x"] < 1e-6
    for name in ("bounce (crossbar)", "bounce (TM)"):
        assert ch[name]["z"] == 1.0


def test_what_puts_the_061_hz_line_into_y_and_z():
    """The paper's simulation lacks the 0.61 Hz line in y and z. Our finding (README):
    * the TM's x swing is kept out of y and z by the x-y mirror symmetry of the apparatus;
    * TM misalignment cannot break it in the consistent model: 7e-5 in y at the paper's 36/-8.4 mrad
      (eq. (1) would give 8 % in y, but still < 1e-3 in z);
    * a crossbar or sensor frame turned about z by gamma puts it in y at y/x = gamma, and the 0.58 Hz
      line in x by the same ratio;
    * only a readout tilt about y by beta puts it in z, at z/x = beta, without moving anything else.
    So a sensor_crosstalk of ~1-2 % (10-20 mrad) explains both channels best."""
    cons = mode_readout(assemble("double", PAPER_ANGLES), 0.61)
    assert cons[1] / cons[0] < 1e-4 and cons[2] / cons[0] < 1e-5
    paper = mode_readout(assemble("double", dict(PAPER_ANGLES, paper_eq1=True)), 0.61)
    assert paper[1] / paper[0] == pytest.approx(0.077, abs=0.005) and paper[2] / paper[0] < 1e-3
    turned = mode_readout(assemble("double", {"a_phi0": 0.02}), 0.61)
    assert turned[1] / turned[0] == pytest.approx(0.02, rel=0.02) and turned[2] / turned[0] < 1e-6
    xt = resolve(["sensor_crosstalk"])
    lin = assemble("double", {"xtalk_ry": 0.015, "xtalk_rz": 0.01}, xt)
    r61 = mode_readout(lin, 0.61)
    assert r61[2] / r61[0] == pytest.approx(0.015, rel=0.02)
    assert r61[1] / r61[0] == pytest.approx(0.01, rel=0.02)
    r58 = mode_readout(lin, 0.58)
    assert r58[0] / r58[1] == pytest.approx(0.01, rel=0.05)   # the price: 0.58 Hz leaks into x by gamma
    base = assemble("double")
    assert np.array_equal(lin.M, base.M) and np.array_equal(lin.K, base.K)   # crosstalk moves no line
