"""DoublePendulum.fmu driven by fmpy only: the lines and channel statements in simulated spectra."""
import math

import numpy as np
import pytest
from fmpy.validation import validate_fmu

from fmu_helpers import logged_error, refused_at_initialization
from peterfmu.analysis import fit_sinusoids
from peterfmu.fmusim import LogCollector, run_fmu, slave
from peterfmu.model import OUTPUTS, assemble
from peterfmu.modes import normal_modes

TM_DISPLACED = {"theta_start": 1e-5, "eta_start": 2e-5, "phi_start": 1e-4, "delta_start": 1e-7}


@pytest.fixture(scope="module")
def fmu(fmu_dir):
    return fmu_dir / "DoublePendulum.fmu"


@pytest.fixture(scope="module")
def ringing(fmu):
    """4000 s from a displaced TM, 0.04 s steps, all eight lines fitted on all channels."""
    t, y = run_fmu(fmu, TM_DISPLACED, stop_time=4000.0, step=0.04)
    expected = [m.frequency_hz for m in normal_modes(assemble("double"))]
    return fit_sinusoids(y, 25.0, expected), expected


def test_fmpy_validate_finds_no_problem(fmu):
    assert validate_fmu(str(fmu)) == []


def test_fmu_rings_at_the_papers_2dof_lines(ringing):
    """The seed paper's reported 2-DoF peaks: within 3 % of 0.40, 0.58 and 0.61 Hz, within 10 % of 1.4 mHz, two bounces in z;
    and every line equals the eigenproblem's to 1e-8 (the record is these lines: residual < 1e-9)."""
    fit, expected = ringing
    assert fit.residual_rms / fit.signal_rms < 1e-9
    np.testing.assert_allclose(fit.frequencies_hz, expected, rtol=1e-8)
    f = fit.frequencies_hz
    assert f[0] == pytest.approx(1.4e-3, rel=0.10)
    assert f[2] == pytest.approx(0.40, rel=0.03) and f[3] == pytest.approx(0.40, rel=0.03)
    assert f[4] == pytest.approx(0.58, rel=0.03) and f[5] == pytest.approx(0.61, rel=0.03)
    assert f[6] > 1.0 and f[7] > 1.0


def test_channel_statements_hold_in_the_simulated_spectra(ringing):
    """Seed paper, Fig. 4: torsion lines in phi and x, 0.40 Hz in x, y and z, 0.58 Hz absent from x,
    two bouncing lines in z. 'In a channel': amplitude > 1e-4 of that channel's strongest line;
    'absent': < 1e-6 of the 0.61 Hz line's x amplitude."""
    fit, _ = ringing
    amp = fit.amplitudes                       # (line, channel)
    rel = amp / amp.max(axis=0, keepdims=True)
    x, y, z, phi = (OUTPUTS.index(c) for c in ("x", "y", "z", "phi"))
    assert rel[0, phi] > 1e-4 and rel[0, x] > 1e-4                   # upper torsion in phi and x
    assert rel[1, phi] > 1e-4                                        # TM torsion in phi
    pair = amp[2] + amp[3]                                           # the 0.40 Hz pair
    assert all(pair[c] > 1e-4 * amp[:, c].max() for c in (x, y, z))
    assert amp[4, x] < 1e-6 * amp[5, x]                              # 0.58 Hz not in x
    assert rel[6, z] > 1e-4 and rel[7, z] > 1e-4                     # two bouncing lines in z


def test_two_instances_and_bad_parameters(fmu):
    a, vra = slave(fmu, "a")
    b, vrb = slave(fmu, "b")
    for s, vr, v in ((a, vra, 1e-5), (b, vrb, 3e-5)):
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.setReal([vr["theta_start"]], [v])
        s.exitInitializationMode()
    for k in range(100):
        a.doStep(k * 0.04, 0.04)
        b.doStep(k * 0.04, 0.04)
    ya, yb = a.getReal([vra["y"]])[0], b.getReal([vrb["y"]])[0]
    assert yb == pytest.approx(3 * ya, rel=1e-12)                    # linear, independent instances
    a.terminate(); a.freeInstance(); b.terminate(); b.freeInstance()
    log = LogCollector.get()
    for name, value, match in (("a_m", -1.0, r"parameter a_m = -1.0 \[kg\] is out of range"),
                               ("a_I33", 1.0, r"a_I33 = 1.0 .*exceeds the sum"),
                               ("a_kappa_t", math.nan, r"parameter a_kappa_t = nan is not finite")):
        refused_at_initialization(fmu, f"bad_{name}", name, value, log).freeInstance()
        assert logged_error(log, f"bad_{name}", match)


def test_double_fmu_output_does_not_depend_on_the_communication_step(fmu):
    t1, y1 = run_fmu(fmu, TM_DISPLACED, stop_time=500.0, step=0.04)
    t2, y2 = run_fmu(fmu, TM_DISPLACED, stop_time=500.0, step=1.0)
    idx = np.searchsorted(t1, t2 - 1e-9)
    scale = np.max(np.abs(y1), axis=0)
    assert np.max(np.abs(y1[idx] - y2) / scale) < 1e-9
