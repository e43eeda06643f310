"""The finite-record line shapes and the Whittle likelihood that compare/diagnose rest on."""
import numpy as np
import pytest

from peterfmu.likelihood import NuisanceFit, Whittle, active_bins, deviance, expected_deviance, modal
from peterfmu.model import OUTPUTS, assemble
from peterfmu.spectral import cross_spectra, mode_kernels
from peterfmu.synth import as_measurement, synthesize


def _brute(mu, b, L):
    """Direct double sums of the module docstring of peterfmu.spectral (O(L^2))."""
    w = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(L) / L)
    z = mu * np.exp(-2j * np.pi * b / L)
    ring = abs(np.sum(w * z ** np.arange(L))) ** 2
    driven = 0.0
    for i in range(L - 1):
        j = np.arange(i + 1, L)
        driven += abs(np.sum(w[j] * mu ** (j - 1 - i) * np.exp(-2j * np.pi * b * j / L))) ** 2
    return ring, driven


@pytest.mark.parametrize("mu", [np.exp(0.7j), 0.97 * np.exp(0.3j), np.exp(-0.001 + 0.2j)])
def test_closed_form_line_shapes_equal_the_direct_sums(mu):
    """Ringdown |D|^2 and driven R of peterfmu.spectral are the closed forms of the windowed sums
    (undamped, damped and lightly damped poles, on and off the line); tolerance 1e-9 relative."""
    L, bins = 64, np.array([3.0, 7.3, 10.0, 20.0, 31.9])
    k = mode_kernels(mu, bins, L)
    for n, b in enumerate(bins):
        ring, driven = _brute(mu, b, L)
        assert k.ringdown[n, 0] == pytest.approx(ring, rel=1e-9)
        assert k.driven[n, 0] == pytest.approx(driven, rel=1e-9)


@pytest.mark.parametrize("offset", [0.0, 1e-9, 1e-6, 1e-4, 3e-3, -9.9e-3, 1.01e-2, 0.03])
@pytest.mark.parametrize("damping", [0.0, 1e-5])
def test_line_shapes_stay_exact_for_a_pole_on_a_bin(offset, damping):
    """An undamped pole on (or within 1e-9 .. 0.03 bins of) a DFT bin is a removable singularity of
    the closed forms, whose round-off grew to 1e25 of the line there (it made a 40-unit dip in the
    profile likelihood of a swing doublet when one line crossed a bin). With the interpolation of
    :data:`peterfmu.spectral.NEAR_BIN` the kernels equal the direct sums to 1e-7 of the line's peak
    at the pole's bin, its neighbours and far away (measured: 3e-8)."""
    L, bins = 256, np.array([1.0, 2.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 10.3, 13.0, 40.0])
    mu = np.exp(2j * np.pi * (10.0 + offset) / L - damping)
    k = mode_kernels(mu, bins, L)
    brute = np.array([_brute(mu, b, L) for b in bins])
    for got, want in ((k.ringdown[:, 0], brute[:, 0]), (k.driven[:, 0], brute[:, 1])):
        assert np.max(np.abs(got - want)) < 1e-7 * want.max()


def test_line_shapes_in_c_equal_the_numpy_ones(monkeypatch):
    """native/kernels.c (peterfmu.fastlik.kernels) computes the closed forms of
    spectral._kernels_numpy: 300 random sets of 5 poles (undamped and damped to 1e-2 per sample)
    at 50 bins, near their lines or anywhere, segments of 40 000 samples (the benchmark record's).
    Tolerance, relative to each mode's own peak: 1e-5 for the driven kernel, 1e-8 for the others.
    Near a line the closed forms lose digits in both implementations alike (measured: driven 5.8e-6,
    ringdown 4.6e-10; at those bins both differ from a long-double direct sum by as much)."""
    from peterfmu import fastlik, spectral
    L = 40000
    if fastlik.kernels(np.ones((1, 1)), np.ones(1), L) is None:
        pytest.skip("no C compiler: the numpy path is the only one")
    rng = np.random.default_rng(1)
    for trial in range(300):
        f = rng.uniform(0, 0.5, 5)
        mu = np.exp(2j * np.pi * f - 10 ** rng.uniform(-9, -2, 5) * rng.integers(0, 2, 5))
        b = np.sort(rng.uniform(0, L / 2, 50)) if trial % 2 else np.round(f[:, None] * L + rng.normal(0, 3, (5, 10))).ravel()
        c = mode_kernels(mu, b, L)
        monkeypatch.setenv("PETERFMU_NATIVE", "0")
        ref = mode_kernels(mu, b, L)
        peak = mode_kernels(mu, np.round(f * L), L)  # each mode at its own line (row j: mode j)
        monkeypatch.setenv("PETERFMU_NATIVE", "1")
        for name, want in vars(ref).items():
            scale = np.diag(peak.driven if name in ("driven", "driven_image", "cross") else peak.ringdown)
            scale = np.sqrt(scale) if name.startswith("amplitude") else scale
            tol = 1e-5 if name == "driven" else 1e-8
            assert np.max(np.abs(getattr(c, name) - want) / scale) < tol, (trial, name)
    # (mode_kernels took the C path: its closed forms are fastlik.kernels' arrays)
    mu2 = np.broadcast_to(mu[None], (len(b), 5))
    assert np.array_equal(spectral._kernels(mu2, b[:, None], L).driven, fastlik.kernels(mu2, b, L)[2])


def test_expected_periodogram_of_a_noise_driven_oscillator_matches_monte_carlo():
    """An undamped oscillator driven by a real white force (non-circular innovations) started at
    rest: the averaged Hann periodogram of 300 realizations equals driven + image + 2 Re(kappa cross)
    within 12 % (Monte-Carlo scatter ~6 %) at a line 3.4 bins from 0 Hz, where the coherent
    mode-mirror term matters most."""
    L, f0 = 1024, 3.44
    mu = np.exp(2j * np.pi * f0 / L)
    kappa = np.exp(0.7j)
    rng = np.random.default_rng(0)
    w = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(L) / L)
    powers = mu ** np.arange(L)
    acc = np.zeros(L // 2 + 1)
    runs = 300
    for _ in range(runs):
        e = rng.standard_normal(L) * np.exp(0.35j)  # E[e^2] = kappa E|e|^2
        a = np.concatenate([[0], np.cumsum(e[:-1] / powers[1:])]) * powers  # a_j = sum_{i<j} mu^(j-1-i) e_i
        acc += np.abs(np.fft.rfft(w * 2 * a.real)) ** 2
    acc /= runs
    b = np.arange(3, 13)
    k = mode_kernels(mu, b, L)
    model = (k.driven + k.driven_image + 2 * np.real(kappa * k.cross))[:, 0]
    assert np.allclose(acc[b], model, rtol=0.12)


@pytest.fixture(scope="module")
def record():
    start = dict(theta_start=2e-5, eta_start=3e-5, phi_start=1e-4, delta_start=1e-7)
    return synthesize("single", start, (), duration=7200, fs=25, seed=3,
                      force_asd=(1e-10,) * 3 + (1e-14,) * 3)


def test_true_model_explains_its_own_record_to_the_noise(record):
    """Data made by the ideal model: with its nuisance fitted, the error (normalised deviance) is ~1
    (0.85 to 1.15: the Welch overlap makes the Wishart normalisation approximate, pure noise gives 0.96)
    and the white sensor noise comes back within 5 % (synth: 1e-9 m, 1e-8 rad per sqrt(Hz))."""
    s = cross_spectra(record.outputs, 25.0, OUTPUTS)
    md = modal(assemble("single"), s, list(range(6)))
    w = Whittle(s, active_bins(s, md.freqs_hz))
    nf = w.fit_nuisance(md)
    full = Whittle(s, np.ones(len(s.freqs), bool))
    S = full.expected(md, full.kernels(md), nf)
    err = deviance(S, s.P, s.nu).mean() / expected_deviance(s.nu, 6)
    assert 0.85 < err < 1.15
    asd = np.sqrt(np.exp(nf.log_noise) * 2 / 25.0) * s.scale
    assert np.allclose(asd, [1e-9] * 3 + [1e-8] * 3, rtol=0.05)


def test_nuisance_gradient_is_the_derivative_of_the_likelihood(record):
    """The analytic gradient of the Whittle log-likelihood in the log nuisance parameters (powers,
    excitations, sensor noise, coherent phases, the carried-in correlation of the degenerate swing
    pair) equals central differences to 1e-3 relative, or 1e-6 of the largest component: the
    round-off of a likelihood whose S spans 11 decades (the ringing lines over the sensor noise)."""
    s = cross_spectra(record.outputs, 25.0, OUTPUTS)
    md = modal(assemble("single"), s, list(range(6)))
    w = Whittle(s, active_bins(s, md.freqs_hz))
    assert w.pairs(md).shape == (2, 1)  # the ideal swing pair is degenerate
    nf = w.fit_nuisance(md)
    ker = w.kernels(md)
    nf = NuisanceFit(0.0, nf.log_p + 0.1, nf.log_s2 - 0.2, nf.log_noise + 0.05, nf.phase + 0.3,
                     np.array([[0.8], [-0.5]]))  # |rho| 0.69: S well conditioned
    _, g = w.loglike(md, ker, nf, grad=True)
    flat = nf.vector()

    def f(v):
        return w.loglike(md, ker, nf.with_vector(v))

    floor = 1e-6 * np.max(np.abs(g))
    for i in range(len(flat)):
        e = np.zeros(len(flat))
        e[i] = 1e-3
        num = (f(flat + e) - f(flat - e)) / 2e-3
        assert num == pytest.approx(g[i], rel=1e-3, abs=max(floor, 1e-2)), i


def test_synthetic_record_as_measurement_keeps_only_the_channels_asked(record):
    """A missing channel (PETER lost theta) is simply absent from the measurement."""
    m = as_measurement(record, channels=("x", "y", "z", "eta", "phi"))
    assert tuple(m.channels) == ("x", "y", "z", "eta", "phi")
    assert m.fs == pytest.approx(25.0)


def _record_of(duration_s, fs=2.0, segments=None):
    from peterfmu.measurement import Measurement
    n = int(duration_s * fs)
    return Measurement("rec.csv", fs, 0.0, {"x": np.zeros(n)}, segments or [(0, n)])


@pytest.mark.parametrize("model", ["single", "double"])
def test_long_records_keep_segments_of_four_slowest_periods_or_half_an_hour(model):
    """Welch segments (peterfmu.compare.welch_segment): a 2 h record is cut into 8 (1600 s, as
    before the cap); a day-long one into segments of max(1800 s, 4 periods of the slowest mode:
    2.2 mHz torsion single, ~1.4 mHz upper torsion double) so that its likelihood visits as many
    bins as a 2 h record's; 0 gives the finest (8 segments), seconds are taken as given. Exact
    (even sample counts)."""
    from peterfmu.compare import MAX_SEGMENT_S, SEGMENT_PERIODS, slowest_mode_hz, welch_segment
    from peterfmu.spectral import segment_length
    f_slow = slowest_mode_hz(assemble(model))
    assert 1e-3 < f_slow < 3e-3
    assert welch_segment(_record_of(7200), f_slow) == segment_length(14400) == 3200
    cap = max(MAX_SEGMENT_S, SEGMENT_PERIODS / f_slow) * 2.0
    day = welch_segment(_record_of(86400), f_slow)
    assert day == int(cap) - int(cap) % 2 and day / 2.0 >= 1800.0
    assert welch_segment(_record_of(86400), f_slow, 0) == segment_length(172800)
    assert welch_segment(_record_of(86400), f_slow, 3600) == 7200
    # gaps: the longest stretch sets the finest segment
    gappy = _record_of(86400, segments=[(0, 20000), (20010, 172800)])
    assert welch_segment(gappy, f_slow, 0) == segment_length(152790)


@pytest.mark.parametrize("seconds, match", [
    (-5.0, r"segment -5.0 s: allowed 0 \(the finest the record allows\) or a length in seconds up to the "
           r"longest stretch, 7200 s"),
    (float("nan"), r"segment nan s: allowed 0"),
    (9000.0, r"segment 9000 s is 18000 samples at 2 Hz: allowed 16 samples \(8 s\) up to the longest stretch, "
             r"7200 s \(or 0 for the finest the record allows\)"),
    (1.0, r"segment 1 s is 2 samples at 2 Hz: allowed 16 samples"),
])
def test_a_segment_the_record_cannot_hold_is_refused_by_name(seconds, match):
    """--segment outside (0, longest stretch]: DataError naming the value and the allowed range."""
    from peterfmu.compare import welch_segment
    from peterfmu.measurement import DataError
    with pytest.raises(DataError, match=match):
        welch_segment(_record_of(7200), 2.2e-3, seconds)


def test_a_start_from_a_model_with_other_modes_falls_back_to_a_cold_nuisance_fit(record):
    """A warm start whose model had another number of modes (a mode stopped oscillating during a
    search: the paper-eq1 story's polish crashed on it) is dropped, not broadcast: the fit equals
    the cold one exactly."""
    from peterfmu.likelihood import Modal
    s = cross_spectra(record.outputs, 25.0, OUTPUTS)
    md = modal(assemble("single"), s, list(range(6)))
    w = Whittle(s, active_bins(s, md.freqs_hz))
    four = w.fit_nuisance(md)
    three = Modal(md.freqs_hz[:3], md.poles[:3], md.vectors[:, :3], md.kappa[:3])
    assert w.fit_nuisance(three, start=four).loglike == w.fit_nuisance(three).loglike


def test_deviance_stays_finite_and_exact_for_matrices_spanning_ten_decades():
    """peterfmu.likelihood.deviance of a Welch matrix against an expected one whose eigenvalues span
    1e10 (a line on a bin over the sensor noise: an LU of S^-1 P hit an exact zero pivot and the
    story's error came out infinite) equals 2 nu (tr - log det - nc) from the eigenvalues of the
    whitened matrix, to 1e-6 relative (the round-off of a condition number of 1e10; measured 3e-8)."""
    rng = np.random.default_rng(4)
    Q, _ = np.linalg.qr(rng.normal(size=(6, 6)) + 1j * rng.normal(size=(6, 6)))
    S = (Q * np.logspace(-4, 6, 6)) @ Q.conj().T
    A = rng.normal(size=(6, 8)) + 1j * rng.normal(size=(6, 8))
    L = np.linalg.cholesky(S)
    P = L @ (A @ A.conj().T / 8) @ L.conj().T
    w = np.linalg.eigvalsh(np.linalg.solve(L, np.linalg.solve(L, P).conj().T).conj().T)
    want = 2 * 7.0 * (np.sum(w) - np.sum(np.log(w)) - 6)
    got = deviance(S[None], P[None], 7.0)[0]
    assert np.isfinite(got) and got == pytest.approx(want, rel=1e-6)


def test_a_mode_above_the_nyquist_frequency_is_matched_where_its_alias_stands():
    """The 8.46 Hz bounce sampled at 2 Hz stands at |8.4613 - 4 * 2| = 0.4613 Hz (a sampled sinusoid
    is its alias). A record with the bounce ringing (delta_start = 10 nm) is explained by the ideal
    model: no mismatch at the alias (it had been reported as a "missing line", the modes being
    matched at 8.46 Hz), and the mode table gives both frequencies. apparent_hz exact to 1e-12."""
    from peterfmu.compare import compare
    from peterfmu.spectral import apparent_hz
    assert apparent_hz(8.4613, 2.0) == pytest.approx(0.4613, abs=1e-12)
    assert apparent_hz(1.7, 2.0) == pytest.approx(0.3, abs=1e-12)
    assert apparent_hz(0.57, 2.0) == pytest.approx(0.57, abs=1e-12)
    syn = synthesize("single", dict(delta_start=1e-8, phi_start=2e-4, theta_start=3e-5), duration=7200.0,
                     fs=2.0, seed=5, force_asd=(3e-11, 3e-11, 1e-12, 1e-14, 1e-14, 1e-14))
    cmp = compare(as_measurement(syn))
    bounce = max(cmp.modes, key=lambda m: m["frequency_hz"])
    assert bounce["frequency_hz"] == pytest.approx(8.4613, abs=1e-3)
    assert bounce["apparent_hz"] == pytest.approx(bounce["frequency_hz"] - 8.0, abs=1e-12)
    assert "z" in bounce["channels"]
    assert any(abs(ln.frequency_hz - bounce["apparent_hz"]) < 2e-3 and "z" in ln.channels for ln in cmp.lines)
    assert cmp.mismatches == [], [m.as_dict() for m in cmp.mismatches]
    assert cmp.error < 1.3


def test_a_record_sampled_below_the_swing_keeps_each_mode_on_its_alias():
    """At 1 Hz the 0.5705 Hz swing stands at 1 - 0.5705 = 0.4295 Hz, reached through its mirror
    pole. A default 2 h record (peterfmu synth's excitation) is explained by the ideal model with
    every line on its mode's alias and no mismatch. Before 2026-12-15 this crashed (LinAlgError):
    the cold start read the swing's power off the kernel of its far pole (1e-10 of the line's) and
    gave it 1e16 of the record."""
    from peterfmu.compare import compare
    cmp = compare(as_measurement(synthesize("single", {}, (), duration=7200.0, fs=1.0, seed=4)))
    seen = sorted(m["apparent_hz"] for m in cmp.modes)
    assert seen[1] == pytest.approx(1.0 - 0.5705204, abs=1e-6) and seen[3] == pytest.approx(8.4613197 - 8, abs=1e-6)
    for ln in cmp.lines:
        assert min(abs(ln.frequency_hz - f) for f in seen) < 3 / 1600.0, ln
    assert len(cmp.lines) == 3 and cmp.mismatches == [] and cmp.error < 1.3


def test_a_numerical_failure_is_reported_by_the_cli_without_a_traceback(tmp_path, capsys, monkeypatch):
    """Should the likelihood ever lose definiteness, the shell user gets one line naming the
    command and what to report, exit status 1, no traceback."""
    import numpy.linalg
    from peterfmu import compare as compare_module
    from peterfmu.cli import main
    from peterfmu.synth import synthesize as synth
    synth(duration=600.0, fs=2.0, seed=1).to_csv(tmp_path / "r.csv")

    def broken(*args, **kwargs):
        raise numpy.linalg.LinAlgError("Matrix is not positive definite")
    monkeypatch.setattr(compare_module.Problem, "__init__", broken)
    monkeypatch.delenv("PETERFMU_TRACEBACK", raising=False)
    assert main(["compare", str(tmp_path / "r.csv")]) == 1
    err = capsys.readouterr().err
    assert "peterfmu compare: error: numerical failure (Matrix is not positive definite)" in err
    assert "Traceback" not in err


def test_a_folded_bounce_skirt_is_explained_by_the_true_model():
    """A 6 h, 1 Hz record with only a vertical force (the 8.46 Hz bounce folded eight times, its
    mirror's skirt over the whole band): the true model's z error in 0.1-1 Hz is within 1.3 of the
    ideal 1 (Wishart scatter of 6 h of bins). It was 1.74 while the model took a mode's innovation
    coherence with its mirror pole's as kappa: over one sample the white force is integrated through
    exp(lambda u), which discounts it by exp(i omega T) sin(omega T) / (omega T) (0.01 here)."""
    from peterfmu.compare import compare
    syn = synthesize("single", {}, (), duration=21600.0, fs=1.0, seed=4, force_asd=(0, 0, 3e-9, 1e-13, 1e-13, 1e-13))
    assert compare(as_measurement(syn)).by_channel["z"]["0.1-1 Hz"] < 1.3


@pytest.mark.parametrize("fs", [4.0, 25.0])
def test_nuisance_scoring_reaches_a_wrong_models_optimum_on_its_own(fs):
    """The ideal model fitted to a record of an anisotropic swing (eps 0.05: a doublet it cannot
    make) is the everyday case of a diagnosis. Fisher scoring must reach the nuisance optimum by
    itself: within fewer than SCORING_STEPS steps, and L-BFGS-B started from its result gains less
    than 0.05 (the likelihood ratios that select effects are compared to ~1). Before the phases the
    record cannot see were held, scoring ran all 30 steps here at both rates (and on the 2 h, 25 Hz
    benchmark record stopped 0.24 below the optimum that it now reaches in 7)."""
    from scipy.optimize import minimize

    from peterfmu import likelihood
    from peterfmu.effects import resolve
    start = dict(theta_start=3e-5, eta_start=-2e-5, phi_start=2e-4, delta_start=1e-8, aniso_eps=0.05,
                 aniso_alpha=-0.2)
    rec = synthesize("single", start, resolve(["swing_anisotropy"]), duration=7200, fs=fs, seed=3,
                     force_asd=(3e-11, 3e-11, 1e-12, 1e-14, 1e-14, 1e-14))
    s = cross_spectra(rec.outputs, fs, OUTPUTS)
    md = modal(assemble("single"), s, list(range(6)))
    w = Whittle(s, active_bins(s, md.freqs_hz))
    ker = w.kernels(md)
    x0 = w.zero(md, *w.initial(md, ker))
    fit = w._fit(md, ker, x0, 1e-3, fixed_noise=False)
    assert w.iterations < likelihood.SCORING_STEPS

    def f(v):
        ll, g = w.loglike(md, ker, fit.with_vector(v), grad=True)
        return -ll, -g

    res = minimize(f, fit.vector(), jac=True, method="L-BFGS-B", options=dict(maxiter=500, gtol=1e-12))
    assert -res.fun - fit.loglike < 0.05


def test_sample_averaged_innovation_coherence_is_the_integral_of_the_mode_over_one_sample():
    """E[e^2] / E|e|^2 of e = int_0^T exp(lambda u) dW (Van Loan's discretisation, which synth uses):
    exp(i omega T) sin(omega T) / (omega T) for an undamped mode, 1 as omega T -> 0, and the ratio of
    the two exponential integrals for a damped one, against a 20 000-point quadrature to 1e-6."""
    from peterfmu.likelihood import sample_coherence
    w, T = 2 * np.pi * 0.56, 0.5
    assert sample_coherence(np.array([1j * w]), 1 / T)[0] == pytest.approx(np.exp(1j * w * T) * np.sin(w * T) / (w * T))
    assert sample_coherence(np.array([1e-7j]), 25.0)[0] == pytest.approx(1.0)
    lam = -0.3 + 1j * w
    u = (np.arange(20000) + 0.5) * T / 20000
    want = np.sum(np.exp(2 * lam * u)) / np.sum(np.exp(2 * lam.real * u))
    assert abs(sample_coherence(np.array([lam]), 1 / T)[0] - want) < 1e-6


def test_curvature_beside_a_bound_keeps_its_cross_term():
    """compare.curvature of a quadratic with Hessian [[4, 1.5], [1.5, 9]] whose first parameter has
    a bound 0.5 below the point (a small loss: its 10-sigma steps leave the range, the function is
    inf there): the diagonal from the side within the bound, the cross term from the two quadrants
    within it, both exact for a quadratic (rel. 1e-9). Until 2026-12-16 the out-of-range quadrants
    made the cross term NaN, and with it every standard error of the fit."""
    from peterfmu.compare import curvature
    H_true = np.array([[4.0, 1.5], [1.5, 9.0]])

    def f(x):
        return np.inf if x[0] < -0.5 else 0.5 * x @ H_true @ x

    H = curvature(f, np.zeros(2), np.array([1e-3, 1e-3]))
    assert np.allclose(H, H_true, rtol=1e-9, atol=0), H


def test_fisher_information_is_the_trace_of_the_derivatives_through_the_inverse(record, monkeypatch):
    """Whittle.loglike's Fisher information, one real matrix product since 2026-12-16, equals the
    definition F_kl = (nu / c) sum_b Re tr(S^-1 dS_k S^-1 dS_l), plus (nu / c) n_rest on the
    sensor-noise diagonal for the noise-only bins, summed here directly (1e-9 of the largest entry:
    both are exact up to the round-off of sums over ~1 900 bins, 1.3e-10 here, as for the complex
    product used before). The numpy path (the native one is compared with it below)."""
    monkeypatch.setenv("PETERFMU_NATIVE", "0")
    s = cross_spectra(record.outputs, 25.0, OUTPUTS)
    md = modal(assemble("single"), s, list(range(6)))
    w = Whittle(s, active_bins(s, md.freqs_hz))
    ker = w.kernels(md)
    nf = w.fit_nuisance(md)
    _, _, F = w.loglike(md, ker, nf, fisher=True)
    _, _, Sinv = w.parts(md, ker, nf)
    dS = w.derivatives(md, ker, nf)
    J = Sinv[None] @ dS
    direct = w.weight * np.einsum("kbij,lbji->kl", J, J).real
    nm, nc = len(md.poles), len(s.channels)
    direct[2 * nm + np.arange(nc), 2 * nm + np.arange(nc)] += w.weight * w.n_rest
    assert np.allclose(F, direct, rtol=0, atol=1e-9 * np.max(np.abs(direct)))


MODELS = [("single", (), {}), ("single", ("swing_anisotropy",), {"aniso_eps": 0.05, "aniso_alpha": -0.2}),
          ("single", ("swing_anisotropy",), {"aniso_eps": 0.001, "aniso_alpha": 0.3}),
          ("single", ("damping",), {"loss_swing": 0.003, "loss_bounce": 0.01}), ("double", (), {})]
"""(model, effects, parameters): the ideal pendulum (a degenerate swing pair), an anisotropy that
splits the pair apart and one that keeps it paired, damped modes, the double pendulum."""


@pytest.mark.parametrize("model, effect, params", MODELS)
def test_native_likelihood_equals_the_numpy_one(record, monkeypatch, model, effect, params):
    """The C loop over bins (peterfmu.fastlik, S = V M V^H from M's entries, Cholesky, K_k =
    L^-1 dS_k L^-H) gives the numpy path's log-likelihood, gradient and Fisher information: the ideal
    pendulum (a degenerate swing pair), an anisotropy that splits the pair apart and one that keeps it
    paired, damped modes (stationary starts), the double pendulum's eight modes, at a nuisance moved off its optimum (phases, pair angles
    random). Tolerances: the log-likelihood 1e-8 relative (S's condition number reaches 2.5e11 there:
    numpy's inverse, its solve and a Cholesky solve differ among themselves by 1e-8, the two paths
    by 1.2e-9 at most); the Fisher information 1e-6 of its largest entry (measured 1e-7 on the pair's
    angle, which the numpy path gets through the explicit inverse, round-off ~ cond eps); the
    gradient 3e-5 of its largest component (where S spans 13 decades, components whose
    terms cancel are round-off in both paths: measured 5e-6, central differences agree with neither
    better)."""
    from peterfmu import fastlik
    from peterfmu.effects import resolve
    if fastlik.native() is None:
        pytest.skip("no C compiler: the numpy path is the only one")
    s = cross_spectra(record.outputs, 25.0, OUTPUTS)
    md = modal(assemble(model, _values(model, effect, params), resolve(effect)), s, list(range(6)))
    rng = np.random.default_rng(7)
    for active in (active_bins(s, md.freqs_hz), np.abs(s.freqs - 0.5705) < 0.02):
        w = Whittle(s, active)
        ker = w.kernels(md)
        monkeypatch.setenv("PETERFMU_NATIVE", "0")
        nf = w.fit_nuisance(md)
        nf = nf.with_vector(nf.vector() + rng.normal(0.0, 0.3, len(nf.vector())))
        ll0, g0, F0 = w.loglike(md, ker, nf, fisher=True)
        monkeypatch.setenv("PETERFMU_NATIVE", "1")
        ll1, g1, F1 = w.loglike(md, ker, nf, fisher=True)
        assert w.parts(md, ker, nf)[0] == ll1
        assert ll1 == pytest.approx(ll0, rel=1e-8, abs=0)
        assert np.allclose(g1, g0, rtol=0, atol=3e-5 * np.max(np.abs(g0)))
        assert np.allclose(F1, F0, rtol=0, atol=1e-6 * np.max(np.abs(F0)))
        rows = rng.random(len(g0)) < 0.6  # on some parameters only (as a fit with some held): those, zero elsewhere
        _, g2, F2 = w.loglike(md, ker, nf, fisher=True, rows=rows)
        assert np.array_equal(g2 == 0, ~rows | (g0 == 0)) and np.allclose(g2[rows], g1[rows], rtol=1e-12, atol=0)
        assert np.allclose(F2, np.where(np.outer(rows, rows), F1, 0.0), rtol=1e-12, atol=0)


@pytest.mark.parametrize("model, effect, params", MODELS)
def test_native_scores_of_every_bin_equal_the_deviance_and_diagonal_of_the_numpy_spectra(record, model, effect,
                                                                                          params):
    """Whittle.scores (the comparison's deviance and model diagonal from the C terms, at every bin
    of the record) against numpy's S over the same bins: deviance() and diag S. Tolerances: the
    diagonal 1e-12 relative (the same sums in another order); the per-bin deviance 1e-4 absolute
    (values 40-240; at the swing line S's condition number reaches 2e11, and there both paths lie
    up to 1.4e-4 from a 40-digit evaluation of the same S and P, mostly log det P's own round-off,
    and up to 4.1e-5 from each other), its mean 1e-9 relative."""
    from peterfmu import fastlik
    from peterfmu.effects import resolve
    from peterfmu.likelihood import deviance
    if fastlik.native() is None:
        pytest.skip("no C compiler: the numpy path is the only one")
    s = cross_spectra(record.outputs, 25.0, OUTPUTS)
    md = modal(assemble(model, _values(model, effect, params), resolve(effect)), s, list(range(6)))
    w = Whittle(s, active_bins(s, md.freqs_hz))
    nf = w.fit_nuisance(md)
    ker = w.kernels(md, (np.arange(len(s.freqs)) + s.first_bin).astype(float))
    S = w.expected(md, ker, nf)
    terms, diag = w.scores(md, ker, nf, fastlik.Arrays(P=(s.P, complex)))
    nc = len(s.channels)
    d_native = 2.0 * s.nu * (terms - np.linalg.slogdet(s.P)[1] - nc)
    d_numpy = deviance(S, s.P, s.nu)
    assert np.allclose(diag, np.einsum("bii->bi", S).real, rtol=1e-12, atol=0)
    assert np.max(np.abs(d_native - d_numpy)) < 1e-4
    assert np.mean(d_native) == pytest.approx(np.mean(d_numpy), rel=1e-9, abs=0)


def test_the_comparison_scores_alike_with_and_without_the_native_likelihood(record, monkeypatch):
    """compare's error and per-channel breakdown from the native terms (Whittle.scores) and from
    numpy's S (PETERFMU_NATIVE=0, the fallback) on the ideal model's fit. Tolerance: 1e-9 relative
    (the per-bin round-off of the test above, averaged over 20 000 bins)."""
    from peterfmu.compare import Problem
    from peterfmu.synth import as_measurement
    pb = Problem(as_measurement(record))
    fit = pb.fit((), ())
    native = pb.evaluate(fit)
    monkeypatch.setenv("PETERFMU_NATIVE", "0")
    pb._evaluated = []
    numpy_ = pb.evaluate(fit)
    assert numpy_ is not native
    assert native.error == pytest.approx(numpy_.error, rel=1e-9, abs=0)
    for ch, bands in numpy_.by_channel.items():
        assert native.by_channel[ch] == pytest.approx(bands, rel=1e-9, abs=0)


@pytest.mark.parametrize("model, effect, params", MODELS)
def test_mode_frequencies_from_the_eigenvalues_alone_are_the_modal_ones(record, model, effect, params):
    """likelihood.mode_frequencies (the searches' line placement) gives modal()'s freqs_hz: the same
    LAPACK eigenvalues with and without eigenvectors on these models (tolerance 1e-12 relative)."""
    from peterfmu.effects import resolve
    from peterfmu.likelihood import mode_frequencies
    s = cross_spectra(record.outputs, 25.0, OUTPUTS)
    lin = assemble(model, _values(model, effect, params), resolve(effect))
    want = modal(lin, s, list(range(6))).freqs_hz
    assert np.allclose(mode_frequencies(lin, s), want, rtol=1e-12, atol=0)


def test_without_a_compiler_the_likelihood_falls_back_to_numpy(monkeypatch, tmp_path):
    """No C source (or no gcc): peterfmu.fastlik.native() and fastlik.kernels() are None and the
    likelihood and the line shapes run in numpy, with no error; a compile that fails the same,
    leaving no half-written library in the cache."""
    from peterfmu import fastlik
    monkeypatch.setattr(fastlik, "_LIB", {})
    monkeypatch.setattr(fastlik, "SOURCES", (tmp_path / "missing.c",))
    assert fastlik.native() is None
    assert fastlik.kernels(np.ones((1, 1)), np.ones(1), 64) is None
    assert mode_kernels(np.exp(0.7j), np.array([3.0]), 64).ringdown.shape == (1, 1)
    bad = tmp_path / "bad.c"
    bad.write_text("this is not C")
    monkeypatch.setattr(fastlik, "_LIB", {})
    monkeypatch.setattr(fastlik, "SOURCES", (bad,))
    monkeypatch.setenv("PETERFMU_CACHE", str(tmp_path / "cache"))
    assert fastlik.native() is None
    assert not list((tmp_path / "cache").iterdir())  # the failed compile left nothing behind


def test_native_likelihood_refuses_a_matrix_that_is_not_positive_definite():
    """An expected matrix that lost definiteness (a trial step so extreme that round-off won) raises
    numpy's LinAlgError naming the bin, as numpy's Cholesky does: the fits catch it."""
    from peterfmu import fastlik
    if fastlik.native() is None:
        pytest.skip("no C compiler")
    nc, nb = 2, 5
    basis = fastlik.Arrays(V=(np.eye(nc), complex), mr=([0, 1], np.intc), mc=([0, 1], np.intc),
                           mk=([0, 1], np.intc))
    kt = np.ones((nb, 2), complex)
    kt[3, 1] = -1.0  # bin 3: diag(1, -1)
    P = fastlik.Arrays(P=(np.broadcast_to(np.eye(nc), (nb, nc, nc)), complex))
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite at bin 3"):
        fastlik.whittle_terms(basis, fastlik.Arrays(kt=(kt, complex)), np.ones(2), P)
    kt[3, 1] = 1.0
    terms, _, _ = fastlik.whittle_terms(basis, fastlik.Arrays(kt=(kt, complex)), np.ones(2), P)
    assert np.allclose(terms, 2.0)  # log det I + tr(I^-1 I)


def _values(model, effect, params):
    from peterfmu.effects import resolve
    from peterfmu.parameters import Values
    return Values(model, params, extra=tuple(r for e in resolve(effect) for r in e.params))


@pytest.mark.parametrize("x, g, stationary", [
    ([0.0, 0.3], [2.0, 0.0], True),      # at the lower bound, pushed out of it; flat inside
    ([1.0, 0.3], [-2.0, 0.0], True),     # at the upper bound, pushed out of it
    ([0.0, 0.3], [-2.0, 0.0], False),    # at the lower bound, but the descent leads inside
    ([0.5, 0.3], [0.0, 1e-3], False),    # inside, with a slope
])
def test_a_search_start_is_stationary_only_where_every_slope_pushes_against_a_bound(x, g, stationary):
    """compare._stationary_in_bounds decides whether a gradient search that stopped at once needs the
    Nelder-Mead fallback (minimising, bounds [0, 1] on both parameters): only where each gradient
    component is zero (below GTOL) or points out of a bound the start sits on is it skipped."""
    from peterfmu.compare import _stationary_in_bounds
    assert _stationary_in_bounds(np.array(x), np.array(g), [(0.0, 1.0), (0.0, 1.0)]) is stationary
