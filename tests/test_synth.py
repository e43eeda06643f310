"""Synthetic records: exact noise-driven sampling, reproducible by seed."""
import numpy as np
import pytest
from scipy.signal import welch

from peterfmu.measurement import read_measurement
from peterfmu.model import OUTPUTS, assemble
from peterfmu.parameters import ParameterError
from peterfmu.synth import DEFAULT_FORCE_ASD, DEFAULT_SENSOR_ASD, synthesize


def test_same_seed_same_record_and_csv_round_trip(tmp_path):
    a, b, c = (synthesize(duration=100.0, seed=s) for s in (3, 3, 4))
    assert np.array_equal(a.outputs, b.outputs) and not np.array_equal(a.outputs, c.outputs)
    a.to_csv(tmp_path / "r.csv", channels=("x", "y", "z", "eta", "phi"))       # no theta, as PETER
    m = read_measurement(tmp_path / "r.csv")
    assert list(m.channels) == ["x", "y", "z", "eta", "phi"] and m.fs == pytest.approx(25.0)
    np.testing.assert_array_equal(m.channels["phi"], a.outputs[:, OUTPUTS.index("phi")])


def test_spectrum_between_the_lines_is_the_models_response_to_the_force_noise():
    """At 2 Hz (between the 0.57 Hz swing and the 8.5 Hz bounce) the x spectrum of a 2 h record is
    |H_x(f)|^2 S_F + the sensor floor, H from the state-space matrices; 15 % (Welch, 56 averages)."""
    rec = synthesize(duration=7200.0, seed=11)
    f, p = welch(rec.outputs[:, 0], fs=25.0, nperseg=2 ** 12)
    A, B, C, _ = assemble("single").state_space()
    k = np.argmin(np.abs(f - 2.0))
    H = C @ np.linalg.solve(2j * np.pi * f[k] * np.eye(len(A)) - A, B)
    model = np.sum(np.abs(H[0]) ** 2 * np.asarray(DEFAULT_FORCE_ASD) ** 2) + DEFAULT_SENSOR_ASD[0] ** 2
    band = slice(k - 5, k + 6)
    assert np.mean(p[band]) == pytest.approx(model, rel=0.15)


def test_a_default_record_shows_every_line_of_the_pendulum():
    """peterfmu synth with its default excitation (DEFAULT_FORCE_ASD) and sensor noise, 2 h at 4 Hz:
    the torsion (2.15 mHz, phi), the swing (0.5705 Hz, x y theta eta) and the bounce (8.46 Hz, seen
    at its alias 0.4613 Hz in z) are all found as lines, and the ideal model, fitted, explains the
    record (error < 1.5, nothing unexplained). Within 3 bins of the model's mode (bin = 1/1600 s)."""
    from peterfmu.exact import Problem
    from peterfmu.residuals import compare_fit
    from peterfmu.synth import as_measurement
    pb = Problem(as_measurement(synthesize(duration=7200.0, fs=4.0, seed=3)))
    df = 1.0 / 1600.0
    want = {0.00214995: {"phi"}, 0.5705204: {"x", "y", "theta", "eta"}, 8.4613197 - 8.0: {"z"}}
    for f, chans in want.items():
        near = [ln for ln in pb.lines if abs(ln.frequency_hz - f) < 3 * df]
        assert near and chans <= set(near[0].channels), (f, [(ln.frequency_hz, ln.channels) for ln in pb.lines])
    cmp = compare_fit(pb, pb.fit())
    assert cmp.error < 1.5 and cmp.unexplained == []


def test_synth_help_states_the_default_noise_levels():
    """The CLI help quotes DEFAULT_FORCE_ASD and DEFAULT_SENSOR_ASD (written out there so that the
    parser need not import the simulator): they must not drift apart."""
    from peterfmu.cli import build_parser
    text = build_parser()._subparsers._group_actions[0].choices["synth"].format_help()
    text = " ".join(text.split())
    import re
    for name, levels in (("DEFAULT_FORCE_ASD", DEFAULT_FORCE_ASD), ("DEFAULT_SENSOR_ASD", DEFAULT_SENSOR_ASD)):
        quoted = re.search(name + r", ([-+.e0-9 ]+)\)", text)
        assert quoted and [float(v) for v in quoted.group(1).split()] == list(levels), (name, text)


def test_a_force_set_to_zero_is_simulated_not_refused():
    """--force-asd with zeros (no force on z, no torques) makes the process noise semidefinite; the
    record is still made, and with no vertical force and the TM at rest z carries sensor noise
    only: its standard deviation is the sensor's, 1e-9 m/sqrt(Hz) * sqrt(fs / 2), within 5 %
    (7200 samples)."""
    rec = synthesize(duration=3600.0, fs=2.0, seed=2, force_asd=(3e-10, 3e-10, 0.0, 0.0, 0.0, 0.0))
    z = rec.outputs[:, OUTPUTS.index("z")]
    assert np.all(np.isfinite(rec.outputs))
    assert np.std(z) == pytest.approx(DEFAULT_SENSOR_ASD[2] * np.sqrt(2.0 / 2.0), rel=0.05)


def test_readout_drift_and_red_noise_have_the_variances_the_likelihoods_model_states():
    """Drifts and Ornstein-Uhlenbeck readout noise as the exact likelihood's model has them
    (peterfmu.kalman.discretize): a random walk whose increments have variance a^2 T / 2 (a the
    one-sided ASD of its rate), and an OU process of PSD a^2 / (1 + (f / f_c)^2), i.e. stationary
    variance a^2 w_c / 4 and lag-one correlation exp(-w_c T) (Uhlenbeck-Ornstein 1930). 14 h at
    4 Hz without forces (200 000 samples): the increments' variance within 2 %, the OU variance
    within 8 % and its correlation within 0.005 (several standard errors of each)."""
    fs, drift, red, fc = 4.0, 3e-9, 2e-7, 0.05
    kw = dict(duration=50_000.0, fs=fs, seed=3, force_asd=(0.0,) * 6, sensor_asd=(1e-13,) * 6)
    syn = synthesize("single", {}, **kw, drift_asd=(drift, 0, 0, 0, 0, 0), red_hz=(fc,),
                     red_asd=((0, 0, 0, red, 0, 0),))
    T, wc = 1.0 / fs, 2 * np.pi * fc
    assert np.var(np.diff(syn.outputs[:, 0])) == pytest.approx(drift ** 2 * T / 2, rel=0.02)
    ou = syn.outputs[:, 3]
    assert np.var(ou) == pytest.approx(red ** 2 * wc / 4, rel=0.08)
    assert np.corrcoef(ou[1:], ou[:-1])[0, 1] == pytest.approx(np.exp(-wc * T), abs=0.005)
    assert np.max(np.abs(syn.outputs[:, [1, 2, 4, 5]])) < 1e-11  # the other channels: white only
    plain = synthesize("single", {}, **kw)
    assert np.array_equal(plain.outputs[:, 1], syn.outputs[:, 1])  # the white noise is the same draw


@pytest.mark.parametrize("kw, match", [
    ({"drift_asd": (1e-9,) * 5}, "drift_asd .*: allowed 6 finite ASDs >= 0"),
    ({"drift_asd": (-1e-9,) + (0,) * 5}, "drift_asd .*: allowed 6 finite ASDs >= 0"),
    ({"red_hz": (0.0,), "red_asd": ((1e-9,) * 6,)}, r"red_hz \(0.0,\): allowed corner frequencies > 0 Hz"),
    ({"red_hz": (0.1,), "red_asd": ((1e-9,) * 5,)}, "red_asd .*: allowed, per corner of red_hz, 6 finite ASDs"),
    ({"red_hz": (0.1, 1.0), "red_asd": ((1e-9,) * 6, (1e-9,) * 2)}, "red_asd .*: allowed, per corner of red_hz"),
    ({"red_hz": ("fast",), "red_asd": ((1e-9,) * 6,)}, "red_hz .*: allowed corner frequencies > 0 Hz"),
])
def test_bad_readout_noise_arguments_are_refused_by_name(kw, match):
    with pytest.raises(ParameterError, match=match):
        synthesize("single", {}, duration=10.0, fs=2.0, **kw)
