"""Fits and diagnoses on the exact likelihood (peterfmu.exact, peterfmu.fitting, peterfmu.diagnose):
unbiased estimates with honest sigmas, hidden effects found, nothing found where nothing is hidden,
also on records of a truth model written here, apart from the project's model."""
import math

import numpy as np
import pytest

from peterfmu.diagnose import diagnose
from peterfmu.effects import resolve
from peterfmu.exact import NoiseSpec, Problem, identifiable_inputs
from peterfmu.fitting import fit
from peterfmu.model import assemble
from peterfmu.residuals import compare_fit
from peterfmu.synth import as_measurement, synthesize
from truth import truth_record

RING = {"theta_start": 1e-5, "eta_start": -5e-6, "phi_start": 1e-4}
"""A ringing start (rad): the lines carry a coherent part through the whole record."""


def record(effects=(), values=None, duration=3600.0, fs=2.0, seed=1, model="single", ring=True, **kw):
    v = {**(RING if ring else {}), **(values or {})}
    return as_measurement(synthesize(model, v, resolve(effects), duration=duration, fs=fs, seed=seed, **kw))


def test_identifiable_inputs_of_the_two_pendulums():
    """In the 1-DoF pendulum tau_x drives theta exactly as F_y does and tau_y eta as F_x: four forcings
    are told apart; in the 2-DoF pendulum a force on the TM also moves the crossbar, a torque does
    not, so all six are."""
    assert identifiable_inputs(assemble("single")) == ("F_x", "F_y", "F_z", "tau_z")
    assert identifiable_inputs(assemble("double")) == ("F_x", "F_y", "F_z", "tau_x", "tau_y", "tau_z")


def test_the_true_model_fits_the_noise_levels_it_was_made_with():
    """synth's levels (DEFAULT_FORCE_ASD, DEFAULT_SENSOR_ASD) come back within 5 % from 2 h at 4 Hz
    (each is known to ~1 % there), and the error of the fitted true model is about 1 (0.7-1.5)."""
    m = record(duration=7200.0, fs=4.0, seed=4)
    pb = Problem(m)
    f = pb.fit()
    truth = {"sensor_x": 1e-9, "sensor_y": 1e-9, "sensor_z": 1e-9, "sensor_theta": 1e-8, "sensor_eta": 1e-8,
             "sensor_phi": 1e-8, "force_F_x": 3e-10, "force_F_y": 3e-10, "force_F_z": 3e-9, "force_tau_z": 1e-13}
    for k, v in truth.items():
        assert f.levels[k] == pytest.approx(v, rel=0.05), k
    assert 0.7 < compare_fit(pb, f).error < 1.5


def _pulls(effects, values, names, seeds, **kw):
    est, sig = [], []
    for seed in seeds:
        r = fit(record(effects, values, seed=seed, **kw), effects)
        est.append([r.values[n] for n in names])
        sig.append([r.errors[n] for n in names])
    est, sig = np.array(est), np.array(sig)
    truth = np.array([values[n] for n in names])
    return (est - truth) / sig, est, sig


def test_pulls_of_the_anisotropy_have_unit_width_and_the_sigmas_equal_the_scatter():
    """Swing anisotropy eps = 0.02 along 0.3 rad hidden in 1 h at 2 Hz with a ringing start, eight
    seeds: the pulls of eps and alpha (16 together) have mean within +-0.3 and width 0.7-1.3; the
    stated sigma equals the RMS error over the seeds within 30 % (the exact likelihood's
    observed information)."""
    values = {"aniso_eps": 0.02, "aniso_alpha": 0.3}
    pulls, est, sig = _pulls(("swing_anisotropy",), values, ["aniso_eps", "aniso_alpha"], range(100, 108))
    assert abs(pulls.mean()) < 0.3
    assert 0.7 < pulls.std(ddof=1) < 1.3
    rms = np.sqrt(np.mean((est - np.array([0.02, 0.3])) ** 2, axis=0))
    assert np.all(np.abs(sig.mean(axis=0) / rms - 1) < 0.3)


def test_pulls_of_a_noise_driven_swing_loss_have_unit_width():
    """loss_swing = 0.005 (Q = 200) hidden in 1 h at 2 Hz records without a ringing start (the line
    is driven by the noise alone), six seeds: mean pull within +-0.3 (with six pulls the mean's own
    scatter is 0.4: within 0.5 here), width 0.7-1.3 of the sample standard deviation's band at six
    (0.55-1.45), sigma vs RMS error within 30 %."""
    values = {"loss_swing": 0.005}
    pulls, est, sig = _pulls(("damping",), values, ["loss_swing"], range(200, 206), ring=False)
    assert abs(pulls.mean()) < 0.5
    assert 0.55 < pulls.std(ddof=1) < 1.45
    rms = np.sqrt(np.mean((est[:, 0] - 0.005) ** 2))
    assert abs(sig[:, 0].mean() / rms - 1) < 0.3


def test_fit_json_has_a_correlation_matrix_and_names_what_is_not_constrained():
    """The correlation matrix has a unit diagonal and entries in [-1, 1]; the swing loss hidden
    (0.01) comes back within 4 sigma; the torsion's loss, whose line (2.2 mHz, width 2.2 mHz x loss)
    is far narrower than the resolution of 1 h, is named (held at its bound of zero or not
    constrained) and has no sigma; the bounce's, seen at its alias, is consistent with zero."""
    m = record(("damping",), {"loss_swing": 0.01}, seed=3)
    r = fit(m, ("damping",))
    j = r.as_json()
    c = np.array([[np.nan if v is None else v for v in row] for row in j["correlation"]["matrix"]])
    ok = np.isfinite(np.diag(c))
    assert np.all(np.diag(c)[ok] == 1.0) and np.all(np.abs(c[np.isfinite(c)]) <= 1.0)
    sw = j["parameters"]["loss_swing"]
    assert sw["sigma"] is not None and abs(sw["value"] - 0.01) < 4 * sw["sigma"]
    assert "loss_torsion" in set(j["unconstrained"]) | set(j["held_at_bound"])
    assert j["parameters"]["loss_torsion"]["sigma"] is None
    b = j["parameters"]["loss_bounce"]
    assert b["sigma"] is None or b["value"] < 3 * b["sigma"]


@pytest.mark.parametrize("seed,fs", [(301, 2.0), (302, 4.0)])
def test_null_single_records_select_nothing(seed, fs):
    """Nothing hidden, 2 h (rates 2 and 4 Hz): the diagnosis over the whole catalogue selects
    nothing at its stated family-wise rate of 1 % per step, and the error is about 1."""
    d = diagnose(record(duration=7200.0, fs=fs, seed=seed))
    assert [s.name for s in d.selected] == []
    assert d.baseline.error < 1.5


HIDDEN = {  # effect or re-estimate: (effects, values, parameter checked)
    "swing_anisotropy": (("swing_anisotropy",), {"aniso_eps": 0.01, "aniso_alpha": -0.4}, "aniso_eps"),
    "damping": (("damping",), {"loss_swing": 1 / 300}, "loss_swing"),
    "sensor_crosstalk": (("sensor_crosstalk",), {"xtalk_ry": 0.01}, "xtalk_ry"),
    "lever_coupling": (("lever_coupling",), {"lever_kx": 3.0}, "lever_kx"),
    "kappa_t": ((), {"kappa_t": 6.77e-9 * 1.2}, "kappa_t"),
}


@pytest.mark.parametrize("name", list(HIDDEN))
def test_a_hidden_effect_is_named_first_fitted_within_3_sigma_and_the_error_falls_to_about_1(name):
    """Each catalogue effect hidden in 2 h at 2 Hz (a 20 % stiffer torsion fibre among them): the
    diagnosis over the whole catalogue names it first, its parameter is within 3 sigma of the
    truth, and the error falls to about 1 (below 1.5) from a baseline at least 10 % higher."""
    effects, values, par = HIDDEN[name]
    d = diagnose(record(effects, values, duration=7200.0, seed=400))
    assert d.selected and d.selected[0].name == name
    first = d.selected[0] if len(d.selected) == 1 else d.selected[-1]
    assert abs(first.parameters[par] - values[par]) < 3 * first.sigmas[par]
    assert d.selected[-1].error < 1.5
    assert d.baseline.error > 1.1 * d.selected[-1].error


def test_sensor_levels_stay_above_the_floor_where_log_l_keeps_its_exact_noise_scaling():
    """A model lacking the record's damping drives the y sensor level towards zero (y read exactly,
    the swing's width put into forcing: here 1e-3 of the x channel's level). The search stops
    at SENSOR_FLOOR (1e-6 of the channel's spread per sample): every sensor level's range starts
    there, the fitted levels are at or above it (within the common scale applied after the search,
    a factor 0.5-2), and at that optimum log L scales with a common noise factor as it must
    (LogLik.scaled, to 1e-9 of the quadratic sum; round-off below the floor broke that by 1e-5)."""
    pb = Problem(record(("damping",), {"loss_swing": 1 / 300}, duration=7200.0, seed=400))
    for c in pb.channels:
        lo, _ = pb.level_bounds(f"sensor_{c}", math.log(1e3 * pb.sensor_floor(c)))
        assert lo == pytest.approx(math.log(pb.sensor_floor(c)), abs=1e-12)
    f = pb.fit()
    assert min(f.levels[f"sensor_{c}"] / pb.sensor_floor(c) for c in pb.channels) > 0.5
    r = pb.evaluate((), f.parameters, f.levels)
    r4 = pb.evaluate((), f.parameters, {k: 2 * v for k, v in f.levels.items()})
    assert abs(r4.value - r.scaled(4.0)) < 1e-9 * abs(r.quadratic)


def test_two_effects_hidden_together_are_both_found():
    """Swing anisotropy and lever coupling together (2 h at 2 Hz): both selected, the error about 1."""
    d = diagnose(record(("swing_anisotropy", "lever_coupling"),
                        {"aniso_eps": 0.01, "aniso_alpha": 0.5, "lever_kx": 3.0}, duration=7200.0, seed=401),
                 names=["swing_anisotropy", "lever_coupling", "sensor_crosstalk", "kappa_t", "damping"])
    assert {"swing_anisotropy", "lever_coupling"} <= {s.name for s in d.selected}
    assert d.selected[-1].error < 1.5


def test_double_pendulum_anisotropy_is_found():
    """The 2-DoF pendulum (forces on the TM drive every mode together), the TM's swing stiffer by 2 %
    along 30 degrees, 1 h at 2 Hz: swing_anisotropy is named first, eps within 3 sigma."""
    values = {"aniso_eps": 0.02, "aniso_alpha": math.radians(30), "theta_start": 1e-5, "eta_start": -5e-6}
    m = as_measurement(synthesize("double", values, resolve(["swing_anisotropy"]), duration=3600.0, fs=2.0,
                                  seed=500))
    d = diagnose(m, "double", names=["swing_anisotropy", "sensor_crosstalk", "kappa_t", "a_kappa_t", "damping"])
    assert d.selected and d.selected[0].name == "swing_anisotropy"
    s = d.selected[0] if len(d.selected) == 1 else d.selected[-1]
    assert abs(s.parameters["aniso_eps"] - 0.02) < 3 * s.sigmas["aniso_eps"]


def test_a_record_of_an_independent_truth_model_with_drifts_and_gaps():
    """The hand-written truth of :func:`truth_record` (20 min at 2 Hz, the doublet split by 4.3 mHz,
    five bins; anisotropy 0.015 along 0.4 rad, forces at the cube centre, a ringing start, a
    random-walk drift in every channel, gaps): with the drifts modelled, the diagnosis names
    swing_anisotropy first, eps and alpha within 3 sigma of the truth, and the error ends about 1
    (below 1.5). (Coloured readout noise enters the likelihood exactly, test_kalman; a fit that
    frees its levels too is slow, README "Known limitations".)"""
    m = truth_record(duration=1200.0, red=False)
    d = diagnose(m, names=["swing_anisotropy", "sensor_crosstalk", "kappa_t", "damping"],
                 noise=NoiseSpec(drift=True))
    assert d.selected and d.selected[0].name == "swing_anisotropy"
    s = d.selected[0] if len(d.selected) == 1 else d.selected[-1]
    assert abs(s.parameters["aniso_eps"] - 0.015) < 3 * s.sigmas["aniso_eps"]
    assert abs(s.parameters["aniso_alpha"] - 0.4) < 3 * s.sigmas["aniso_alpha"]
    assert d.selected[-1].error < 1.5


def test_missing_theta_channel_still_finds_the_anisotropy():
    """PETER lost theta: the diagnosis on x, y, z, eta, phi only still names swing_anisotropy first."""
    syn = synthesize("single", {**RING, "aniso_eps": 0.02, "aniso_alpha": -0.2}, resolve(["swing_anisotropy"]),
                     duration=3600.0, fs=2.0, seed=12)
    m = as_measurement(syn, channels=("x", "y", "z", "eta", "phi"))
    d = diagnose(m, names=["swing_anisotropy", "sensor_crosstalk", "kappa_t", "damping"])
    assert d.selected and d.selected[0].name == "swing_anisotropy"


def test_a_line_outside_the_catalogue_is_reported_unexplained_with_a_hint():
    """An external 0.3 Hz disturbance in x (no mode there): it stays in the innovations of every model
    and in the unexplained list, with a hint."""
    m = record(seed=5)
    t = np.arange(m.n) / m.fs
    m.channels["x"] = m.channels["x"] + 2e-7 * np.sin(2 * np.pi * 0.3 * t)
    d = diagnose(m, names=["swing_anisotropy", "sensor_crosstalk", "damping"])
    near = [u for u in d.unexplained if abs(u["frequency_hz"] - 0.3) < 2e-3]
    assert near and "x" in near[0]["channels"] and near[0]["hint"]


def test_a_numerical_failure_is_reported_by_the_cli_without_a_traceback(tmp_path, capsys, monkeypatch):
    """Should the filter ever lose definiteness, the shell user gets one line naming the command and
    what to report, exit status 1, no traceback."""
    import numpy.linalg

    from peterfmu import exact
    from peterfmu.cli import main
    synthesize(duration=600.0, fs=2.0, seed=1).to_csv(tmp_path / "r.csv")

    def broken(*args, **kwargs):
        raise numpy.linalg.LinAlgError("Matrix is not positive definite")
    monkeypatch.setattr(exact.Problem, "fit", broken)
    monkeypatch.delenv("PETERFMU_TRACEBACK", raising=False)
    assert main(["compare", str(tmp_path / "r.csv")]) == 1
    err = capsys.readouterr().err
    assert "peterfmu compare: error: numerical failure (Matrix is not positive definite)" in err
    assert "Traceback" not in err


def test_score_statistics_match_the_likelihood_ratios_near_the_null_and_exist_at_a_bound():
    """On a null 2 h record (2 Hz) the score statistic of a candidate at the current model is the
    likelihood ratio of its fit to second order: for the damping (its losses start at the bound 0:
    one-sided differences) and the kappa_t re-estimate (interior) within 5 % + 0.05; the swing
    anisotropy at eps = 0 (its angle unseen there) gets a finite statistic, not NaN."""
    d = diagnose(record(duration=7200.0, fs=2.0, seed=6), names=["swing_anisotropy", "damping", "kappa_t"])
    by = {c.name: c for c in d.candidates}
    for name in ("damping", "kappa_t"):
        assert by[name].score == pytest.approx(by[name].lr, rel=0.05, abs=0.05), name
    assert np.isfinite(by["swing_anisotropy"].score) and by["swing_anisotropy"].score >= 0
    assert d.selected == []


def test_a_fit_whose_optimum_is_on_a_bound_reaches_it():
    """log L rising steeply toward the bound 0.2 of its parameter (a sensor rotation's looks so from
    zero): the optimizer's step to the bound, x0 + u s with the scale s = 3.7e-4 that rounds just
    past 0.2 in floating point, is clipped onto it and valid, so the fit ends on the bound (it was
    refused there and the fit stopped at its start, zero); tolerance 1e-12."""
    from peterfmu.exact import guarded
    pb = Problem(as_measurement(synthesize("single", {}, duration=200.0, fs=2.0, seed=3)))
    assert (0.2 / 3.7e-4) * 3.7e-4 > 0.2  # (the rounding this test is about)
    pb._scales = lambda f, x, bounds, f0: np.array([3.7e-4])
    bounds = [(-0.2, 0.2)]
    f = guarded(lambda x: 1e4 * x[0], bounds)
    x, fx, _ = pb._maximize(f, np.array([0.0]), bounds, f(np.array([0.0])), 50)
    assert x[0] == pytest.approx(0.2, abs=1e-12) and fx == pytest.approx(2000.0, rel=1e-12)


def test_whittle_levels_recover_the_levels_of_an_averaged_periodogram():
    """Coefficients of a spectrum linear in them (a Lorentzian line driven by a force, a white
    floor) from an 8-segment averaged periodogram drawn about it: the Whittle optimum within 10 % of
    the truth (the line's ~160 bins give its level ~3 % statistical). Where the line is a half-width off in the data
    (a model that misplaces it), relative least squares leave the force at less than half its
    value, the Whittle optimum above it, as the exact likelihood pays for the line's power."""
    from peterfmu.exact import whittle_levels
    rng = np.random.default_rng(4)
    f = np.linspace(0.0, 2.0, 2000)

    def line(f0):
        return 1.0 / ((f - f0) ** 2 + 0.05 ** 2)

    X = np.stack([line(1.0), np.ones_like(f)], axis=-1)
    truth = np.array([0.25, 1.0])  # the line 100 times the floor at its peak
    data = (X @ truth) * rng.chisquare(16, f.size) / 16
    c = whittle_levels(X, data)
    np.testing.assert_allclose(c, truth, rtol=0.1)
    moved = (np.stack([line(1.05), np.ones_like(f)], axis=-1) @ truth) * rng.chisquare(16, f.size) / 16
    rel = whittle_levels(X, moved, iterations=0)
    whi = whittle_levels(X, moved)
    assert rel[0] < 0.5 * truth[0] < truth[0] < whi[0]


def test_a_noise_fit_of_a_model_lacking_the_doublet_keeps_the_better_of_its_starts():
    """The ideal model on a record with a hidden anisotropy (1 h at 4 Hz, the bench's record): its
    noise has several optima, and the one reached from the spectral start with the higher log L
    at the start is not the best (here 6.7e4 lower than the other start's). The fit of the noise
    alone runs from both and keeps the better, to 1e-6 of it."""
    from peterfmu.bench import _record
    pb = Problem(as_measurement(_record(3600.0, 4.0)), "single")
    alone = [pb.fit(levels=st).loglike for st in pb.noise_start((), {}, every=True)]
    assert max(alone) - min(alone) > 1e3  # (the claim's premise: the starts lead to different optima)
    assert pb.fit().loglike >= max(alone) - 1e-6


def test_a_joint_fit_after_a_model_that_explains_every_line_needs_no_spectral_starts():
    """Once the anisotropy is in the model (1 h at 4 Hz, the bench's record: no line left
    unexplained), the noise has one optimum near the current levels: the damping candidate's joint
    fit from its noise-held levels alone ends where the fit from those and both spectral starts
    ends (log L within 0.01, the optimizer's tolerance), in at most half the evaluations."""
    from peterfmu.bench import _record
    from peterfmu.candidates import candidate
    from peterfmu.diagnose import _full_fit, _held_fit, _merge
    pb = Problem(as_measurement(_record(3600.0, 4.0)), "single")
    null = pb.fit()
    names = ("aniso_eps", "aniso_alpha")
    held = _held_fit(pb, ("swing_anisotropy",), names, null.parameters,
                     pb.starts(("swing_anisotropy",), names, null.parameters), null.levels)
    current = _full_fit(pb, held)
    assert compare_fit(pb, current).unexplained == []  # (the claim's premise)
    c = candidate("damping", "single")
    effects = _merge(current.effects, c.effects)
    f = _held_fit(pb, effects, c.fit, current.parameters, pb.starts(effects, c.fit, current.parameters),
                  current.levels)
    n0 = pb.evaluations
    every = _full_fit(pb, f, lacking=True)
    n1 = pb.evaluations
    pb._memo.clear()  # (the points the first fit evaluated are not remembered for the second)
    alone = _full_fit(pb, f, lacking=False)
    n2 = pb.evaluations
    assert alone.loglike == pytest.approx(every.loglike, abs=0.01)
    assert n2 - n1 <= 0.5 * (n1 - n0)


def test_a_point_evaluated_again_costs_no_evaluation_and_gives_the_same_value():
    """Problem.evaluate remembers its values: the same point again gives the same log L (to the
    bit: tolerance 0) without a run of the filter; another point, or one with the per-sample
    records asked for, runs it."""
    pb = Problem(record(duration=600.0, fs=2.0, seed=5))
    levels = pb.noise_start()
    a = pb.evaluate((), {}, levels).value
    n = pb.evaluations
    assert pb.evaluate((), {}, dict(levels)).value == a and pb.evaluations == n
    pb.evaluate((), {"kappa_t": 1.01 * pb.values(()).values["kappa_t"]}, levels)
    pb.evaluate((), {}, levels, keep=True)
    assert pb.evaluations == n + 2


def test_fits_side_by_side_give_the_fits_one_after_the_other():
    """Problem.map (a step's candidates fitted in threads, each evaluating serially) returns what the
    same fits give one after the other, in the items' order, to the last bit (the filter is
    deterministic: tolerance 0); inside it a fit's own differences run serially (no threads within
    threads)."""
    import threading
    m = record(duration=600.0, fs=2.0, seed=5)
    pb = Problem(m, threads=2)
    serial = Problem(m, threads=1)
    levels = serial.noise_start()
    names = ["kappa_t", "l_c", "kappa_b"]

    def one(problem, name):
        f = problem.fit((), (name,), levels=levels, free_noise=False, maxiter=20)
        return f.parameters[name], f.loglike

    expect = [one(serial, n) for n in names]
    inner = []
    orig = pb._map

    def spy(f, points):
        inner.append((threading.current_thread().name, getattr(pb._local, "inside", False)))
        return orig(f, points)

    pb._map = spy
    got = pb.map(lambda n: one(pb, n), names)
    assert got == expect
    assert inner and all(flag for _, flag in inner)
    assert not getattr(pb._local, "inside", False)  # (the flag is the worker's, reset after each item)


def test_a_common_rotation_about_z_of_apparatus_and_readout_is_named_as_the_flat_combination():
    """With isotropic forcing and sensors, turning the anisotropy's axes, the lever vector and the
    readout about z by one angle leaves the model unchanged: the first-order information
    (innovations' derivatives) is singular along d aniso_alpha = d xtalk_rz = 1,
    d lever_kx = -lever_ky, d lever_ky = lever_kx (the rotation's tangent). Its smallest
    eigenvector must be that direction to 1e-6 relative (central differences of the innovations)."""
    from peterfmu.exact import ExactFit, describe_flat, guarded
    effects = ("swing_anisotropy", "lever_coupling", "sensor_crosstalk")
    truth = {"aniso_eps": 0.05, "aniso_alpha": -0.2, "lever_kx": 11.7, "lever_ky": -2.2,
             "xtalk_rx": 2e-5, "xtalk_ry": -3e-5, "xtalk_rz": 1e-4}
    m = record(effects, truth, duration=1800.0, fs=2.0, seed=7)
    pb = Problem(m)
    names = tuple(truth)
    levels = {"sensor_x": 1e-9, "sensor_y": 1e-9, "sensor_z": 1e-9, "sensor_theta": 1e-8, "sensor_eta": 1e-8,
              "sensor_phi": 1e-8, "force_F_x": 3e-10, "force_F_y": 3e-10, "force_F_z": 3e-9, "force_tau_z": 1e-13}
    params = {**pb.values(effects).values, **truth}
    fit = ExactFit(effects, params, names, levels, pb.evaluate(effects, params, levels).value, len(names) + 10)
    full, x, bounds = pb.full_vector(fit)
    f = guarded(lambda xx: pb._at(fit, xx).value, bounds)
    h = 0.5 * pb._scales(f, x, bounds, f(x))  # (the covariance's steps: half a standard error)
    flat = pb._flat_direction(fit, x, np.arange(len(x)), h, full)
    expect = {"aniso_alpha": 1.0, "lever_kx": 2.2, "lever_ky": 11.7, "xtalk_rz": 1.0}
    assert set(flat) == set(expect)
    for n, v in expect.items():
        assert flat[n] == pytest.approx(v, rel=1e-6), n
    assert "d lever_ky = 11.7" in describe_flat(flat)


def test_the_inference_runs_blas_on_one_thread_and_restores_it():
    """Inside a function wrapped by one_blas_thread (diagnose, fit, every CLI command) each BLAS
    library numpy and scipy load runs on one thread (the likelihood's own threads use the cores);
    afterwards the caller's setting is back (exact counts, threadpoolctl's report)."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    import scipy.linalg  # noqa: F401  (scipy's own OpenBLAS loaded)
    from peterfmu.exact import one_blas_thread

    def blas_threads():
        return [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]

    with threadpoolctl.threadpool_limits(2, "blas"):  # (the tests' environment holds BLAS at 1: conftest)
        before = blas_threads()
        inside = one_blas_thread(blas_threads)()
        after = blas_threads()
    assert before and all(n == 2 for n in before)
    assert all(n == 1 for n in inside) and len(inside) == len(before)
    assert after == before
